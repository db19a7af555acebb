"""Flying a targeted re-inspection plan (docs/reinspection.md, "For the mission controller").

`ReinspectionFlight` is installed on the `MissionController` (``ctl.reinspection``) by
`execute` when the run has a `ReinspectionPlan`; the controller's `_fly_row` then hands every
`RowPlan` of the plan (one per segment, same index and flight order) to `fly_row`:

1. GNSS transit to the segment's anchor view point (as for a row: climb first unless the straight
   line stays clear of the plant, `MissionController.climb_first`);
2. association started with the planner's anchor (`segment_association_params`: init "gap" for a
   bench gap, "end" for a bench end) and the anchor confirmed visually (`SegmentAnchorConfirmation`:
   the labelled gap ``(bench_a, bench_b) == segment.anchor_benches`` -- or the bench end -- with an
   accepted, plausible PnP pose in N of 2N frames; the same bounded search along the row as a row);
3. the legs of `segment_legs`, in order:
   - pass legs (on the pass line) flown like a row: RowFollower, vision closed loop, patches on;
   - dive legs (to, between and back from the close-ups) flown as a relative move from the last
     verified pass pose: the target is the model-frame viewpoint shifted by the vision offset, which
     is frozen because the association is frozen during the dive (`CloseupFrames` replaces the
     per-frame chain: detector only, no association, no PnP, no offset update). At close range the
     association is not reliable (docs/reinspection.md), so it is not asked;
   - at a `Hold`: hover at the viewpoint with the close-up's yaw and gimbal pitch; `CloseupFrames`
     cuts the patch of the plan's module id from every frame, with the held pose (GNSS camera
     position + frozen vision offset, gimbal attitude) choosing the detection under the projected
     module, through the normal `module_patch` + `PatchStore.offer` path; saved patches go to
     `CloseupHold.offer` until it is "done" or "timeout" (bounded);
   - back on the pass the association re-acquires itself: the frame gap of the dive makes the
     pipeline drop its tracks and seed a fresh associator from the dead-reckoned pose.
4. `finish` writes closeups.csv and returns the summary fields; `closeup_truth` (sim only) checks each
   close-up patch against the flight folder's truth.
"""

from __future__ import annotations

import asyncio
import csv
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from inspector.camera import project_points
from inspector.errors import InspectorError
from inspector.estimation.localizer import PoseEstimate
from inspector.mission.guidance import RowTrack
from inspector.mission.inspection import AnchorConfirmation, FrameResult, RowGeometryMetrics
from inspector.mission.reinspection import (CloseupHold, CloseupPlan, Hold, ReinspectionPlan, SegmentPlan,
                                            segment_association_params, segment_legs, write_reinspection)
from inspector.mission.row_check import position_with_attitude, set_attitude
from inspector.types import Detections, Pose
from inspector.vision.patches import module_patch

log = logging.getLogger("inspector.mission")

CLOSEUP_FIELDS = ("module_id", "segment", "order", "state", "saved", "frame", "hold_s", "gsd_mm_px",
                  "gsd_target_mm_px", "view_angle_deg", "distance_m", "planned_gsd_mm_px", "reason")


class SegmentAnchorConfirmation(AnchorConfirmation):
    """The segment's planned anchor seen, associated and localized in N of the last 2N frames.

    For a "bench_gap" segment a frame counts when the association reports the labelled gap with
    ``(bench_a, bench_b) == anchor_benches`` (`FrameResult.gaps`), the localizer accepted a PnP
    pose and it agrees with GNSS (`plausible`, or `accept` when given: the controller's
    `_anchor_accept`, which also counts poses beyond the GNSS + model budget when the row check
    follows); for a "bench_end" segment the bench end, as `AnchorConfirmation`.
    """

    def __init__(self, frames_needed: int, anchor_type: str, anchor_benches: tuple[int, int],
                 window: int | None = None, accept=None) -> None:
        super().__init__(frames_needed, window, accept)
        if anchor_type not in ("bench_gap", "bench_end"):
            raise InspectorError(f"segment anchor_type {anchor_type!r} is not 'bench_gap' or 'bench_end'")
        self.anchor_type = anchor_type
        self.anchor_benches = (int(anchor_benches[0]), int(anchor_benches[1]))

    def counts(self, r: FrameResult) -> bool:
        if self.anchor_type == "bench_end":
            return super().counts(r)
        seen = any((a, b) == self.anchor_benches for a, b in r.gaps)
        return bool(seen and r.estimate.status == "pnp" and self._accept(r))


@dataclass(frozen=True, slots=True)
class CloseupRecord:
    """Outcome of one close-up hold.

    state : "done", "timeout" or "skipped" (the flight ended before it); saved : a patch met the request
    frame : frame of the patch that completed the hold (-1 if none); hold_s : time held [s]
    gsd_mm_px, view_angle_deg, distance_m : of that patch (else of the best valid one, nan if none)
    """

    module_id: str
    segment: int
    order: int
    state: str
    saved: bool
    frame: int
    hold_s: float
    gsd_mm_px: float
    gsd_target_mm_px: float
    view_angle_deg: float
    distance_m: float
    planned_gsd_mm_px: float
    reason: str


class CloseupFrames:
    """The per-frame chain during the dives and close-up holds (`FramePipeline.frame_hook`).

    Detector only: the association and the localizer's filter are frozen (the frames do not reach
    them), so the vision offset is frozen too. The held pose is odometry from the last verified pass
    pose (the pipeline's last accepted PnP pose, moved by the telemetry velocity integrated frame to
    frame: a relative move, immune to the GNSS position's drift), with the gimbal attitude; without a
    verified pose or velocities it is the GNSS camera position + the frozen vision offset. During a
    hold (``hold`` set and past its settling time) the module of the plan is cut from the frame: the
    held pose projects the module; among the detections of about its projected size (each side
    within `size_tol`, `closeup_detection`) the one whose centre is nearest to the projection (within
    `match_frac` of the projected module size) gives the corners; `module_patch` + `PatchStore.offer` store it under the plan's module id, and every saved
    patch goes to `CloseupHold.offer`. detections.jsonl and poses.csv (the held pose as "kalman")
    get their lines, the flight folder its frame and truth, as in `FramePipeline.process`.
    """

    def __init__(self, pipeline, offset_m: np.ndarray, match_frac: float = 0.5, start=None,
                 size_tol: float = 0.35, aspect_tol: float = 0.12) -> None:
        self.pipe = pipeline
        self.offset_m = np.asarray(offset_m, float).reshape(3)
        self.match_frac, self.size_tol, self.aspect_tol = float(match_frac), float(size_tol), float(aspect_tol)
        self.hold: CloseupHold | None = None
        self.t0_mono = 0.0  # monotonic clock of the frame time base (FrameResult.t_s) at hold start
        self.best: tuple | None = None  # (frame, quality) of the patch that completed the hold
        self.best_valid: tuple | None = None  # (frame, quality) of the best valid patch seen
        self.last: tuple | None = None  # (frame, t_s, Detections, telemetry) of the last frame (the row check)
        ref = getattr(pipeline, "_ref", None)  # (t_s, pose) of the last accepted PnP frame
        self._odo: tuple[float, np.ndarray] | None = (ref[0], np.asarray(ref[1].position_m, float)) if ref else None
        self.source = "odometry from the last PnP pose" if self._odo is not None else "gnss+offset"
        if start is not None:  # (t_s, position) consistent with the held attitude
            self._odo = (float(start[0]), np.asarray(start[1], float).reshape(3))
            self.source = "odometry from the attitude-held fix"

    def held_pose(self, t_s: float, tel) -> Pose | None:
        if tel is None:
            return None
        pos, _, rot = self.pipe.localizer.telemetry_to_model(tel)
        if rot is None:
            return None
        if self._odo is not None:
            th = getattr(self.pipe, "tel_history", None)
            d = th.displacement_enu_m(self._odo[0], t_s) if th is not None and t_s > self._odo[0] else None
            if d is not None:
                self._odo = (t_s, self._odo[1] + d)
                return Pose(rot, self._odo[1].copy())
            if t_s <= self._odo[0]:
                return Pose(rot, self._odo[1].copy())
            self._odo, self.source = None, "gnss+offset"  # the velocity history does not cover it
        if pos is None:
            return None
        return Pose(rot, pos + self.offset_m)

    def __call__(self, frame, tel, save_patches: bool) -> FrameResult:
        p = self.pipe
        t0 = time.perf_counter()
        img = frame.image
        dets: Detections = p.detector.detect(img)
        t1 = time.perf_counter()
        pose = self.held_pose(frame.t_s, tel)
        self.last = (frame.index, frame.t_s, dets, tel)
        ids: list[str | None] = [None] * len(dets.modules)
        written = 0
        hold = self.hold
        if hold is not None and pose is not None and dets.modules:
            mid = hold.closeup.module_id
            mi = p.plant.index(mid)
            m = p.plant.modules[mi]
            uv, depth = project_points(p.cam, pose, p.plant.corners_m[mi])
            if (depth > 0).all():
                k = closeup_detection(dets, uv, self.match_frac, self.size_tol, self.aspect_tol)
                if k is not None:
                    ids[k] = mid
                    st = hold.state(frame.t_s)
                    if save_patches and st == "holding" and p.patch_store is not None:
                        x = dets.modules[k]
                        corners = np.asarray(x.corners_px, float) if x.logical_rc is not None else None
                        patch, q, _ = module_patch(img, p.cam, pose, p.plant.corners_m[mi], m.width_m, m.height_m,
                                                   p.patch_params, detected_center_px=x.center_px,
                                                   detected_corners_px=corners)
                        if q.valid and (self.best_valid is None or q.gsd_mm_px < self.best_valid[1].gsd_mm_px):
                            self.best_valid = (frame.index, q)
                        if p.patch_store.offer(mid, frame.index, frame.t_s, pose, patch, q):
                            written += 1
                            if hold.offer(frame.t_s, q) and self.best is None:
                                self.best = (frame.index, q)
        gnss, _, _ = p.localizer.telemetry_to_model(tel) if tel is not None else (None, None, None)
        est = PoseEstimate(frame.index, frame.t_s, pose, None, None, 0, math.nan, "frozen",
                           reason=f"close-up: association frozen, held pose from {self.source}")
        if p.run is not None:
            p.run.detections(frame.index, frame.t_s, dets, ids, [None] * len(ids), [], False,
                             extra={"status": "frozen", "reason": est.reason, "association": "frozen"})
            if pose is not None:
                p.run.pose(frame.index, frame.t_s, pose, "kalman", math.nan, 0)
        p.record_flight_frame(frame)
        p.n_frames += 1
        t2 = time.perf_counter()
        return FrameResult(frame.index, frame.t_s, est, len(dets.modules), sum(1 for i in ids if i), False, "frozen",
                           written, gnss, (t1 - t0) * 1e3, (t2 - t0) * 1e3)


def closeup_detection(dets: Detections, module_px: np.ndarray, match_frac: float = 0.5,
                      size_tol: float = 0.35, aspect_tol: float = 0.12) -> int | None:
    """Index of the detection that shows the close-up's module, projected at `module_px` (4, 2) with
    the held pose; None if none qualifies.

    A detection qualifies when its shorter and longer sides are within `size_tol` (relative) of the
    projected module's, its aspect ratio (long / short) within `aspect_tol` of the projected one, and
    its centre within `match_frac` of the projected shorter side from the projected centre; the
    nearest qualifying one is taken. Measured on PPA2 (U-Net, 6 m, the lighter benches 3/4): the
    nearest detection was a fragment of the module (33x61 to 160x100 px against 220x430 px) in 4 of 5
    close-ups, 43-87 px from the module's centre, and its patch was cut there; with the size rule
    alone, 2 of 10 were cut from truncated detections (281x370 and 240x379 px: aspect 1.32 and 1.58
    against 1.97; the whole ones 1.82-1.96 against 1.91-1.97).
    """
    uv = np.asarray(module_px, float).reshape(4, 2)
    if not dets.modules:
        return None
    c = uv.mean(axis=0)
    sides = [0.5 * (np.linalg.norm(uv[1] - uv[0]) + np.linalg.norm(uv[2] - uv[3])),
             0.5 * (np.linalg.norm(uv[3] - uv[0]) + np.linalg.norm(uv[2] - uv[1]))]
    lo, hi = min(sides), max(sides)
    best, best_d = None, math.inf
    for i, d in enumerate(dets.modules):
        w, h = sorted(float(v) for v in d.size_px)
        if not (abs(w / lo - 1.0) <= size_tol and abs(h / hi - 1.0) <= size_tol):
            continue
        if not (w > 0 and abs((h / w) / (hi / lo) - 1.0) <= aspect_tol):
            continue
        dist = float(np.linalg.norm(np.asarray(d.center_px, float) - c))
        if dist <= match_frac * lo and dist < best_d:
            best, best_d = i, dist
    return best


def _pass_leg(a_kind: str, b_kind: str) -> bool:
    return a_kind != "closeup" and b_kind != "closeup"


class ReinspectionFlight:
    """Flies the segments of a `ReinspectionPlan` for a `MissionController`.

    Parameters
    ----------
    rplan : the re-inspection plan (its `plan` is the controller's plan)
    plant : the model plant
    run_dir : run folder (plan.geojson is rewritten with the re-inspection features; closeups.csv)
    """

    def __init__(self, rplan: ReinspectionPlan, plant, run_dir: Path) -> None:
        self.rplan, self.plant = rplan, plant
        self.row_checks: list[dict] = []  # per segment: frames, scores per shift, shift applied
        self.run_dir = Path(run_dir)
        self.records: dict[str, CloseupRecord] = {}
        self.anchors: list[dict] = []  # per segment: anchor type, benches, confirmed frames
        write_reinspection(rplan, self.run_dir / "plan.geojson")

    # ------------------------------------------------------------------ per segment
    def segment_of(self, rp) -> SegmentPlan:
        for i, r in enumerate(self.rplan.plan.rows):
            if r is rp or r == rp:
                return self.rplan.segments[i]
        raise InspectorError(f"row plan of row {rp.row} is not a segment of the re-inspection plan")

    async def fly_row(self, ctl, rp) -> bool:
        seg = self.segment_of(rp)
        try:
            return await self._fly_segment(ctl, rp, seg)
        finally:
            ctl.pipeline.frame_hook = None
            for c in self.rplan.closeups:
                if c.segment == seg.index and c.module_id not in self.records:
                    self._record(c, None, None, "skipped", "the segment ended before this close-up")

    async def _fly_segment(self, ctl, rp, seg: SegmentPlan) -> bool:
        sh = ctl.sh
        sh.row = rp.row
        ctl._row_metrics = RowGeometryMetrics(ctl.plant, rp)
        # 1. GNSS transit to the anchor view point
        ctl.set_phase(f"transit to segment {seg.index + 1} (row {rp.row})")
        anchor = np.asarray(rp.anchor_view_m, float)
        await self._attitude(ctl, rp.yaw_deg, rp.gimbal_pitch_deg)
        cur = ctl.cam_vehicle_now() + ctl.offset_now()
        if ctl.climb_first(cur, anchor):
            if not await ctl._goto(np.array([cur[0], cur[1], anchor[2]]), ctl.cfg.planner.transit_speed_m_s,
                                   "climb to transit height"):
                return False
        if not await ctl._arrive(anchor, ctl.cfg.planner.transit_speed_m_s,
                                 f"anchor view point of segment {seg.index + 1}"):
            return False
        # 2. association from the planned anchor, confirmed visually (bounded search along the row)
        ap = segment_association_params(seg)
        ctl.start_association(rp, ap.init)
        what = (f"bench gap {seg.anchor_benches[0]}/{seg.anchor_benches[1]}" if seg.anchor_type == "bench_gap"
                else f"bench end of bench {seg.anchor_benches[0]}")
        ctl.set_phase(f"anchor segment {seg.index + 1}")
        ctl.monitor.set_vision_required(False)
        # poses beyond the budget count when the row check follows: PPA2 seed 2 labelled the right row at
        # 6.1-6.2 m (budget 6 m) and searched along the row for 8 s (4.8 m) until an association took row 0
        conf = SegmentAnchorConfirmation(ctl.p.anchor_frames, seg.anchor_type, seg.anchor_benches,
                                         accept=ctl._anchor_accept(rp))
        if not await ctl._confirm_anchor(rp, anchor, conf, ap.init, f"segment {seg.index + 1}: {what}",
                                         f"segment {seg.index + 1}: {what} of row {rp.row}", hold_arrival=True):
            return False
        self._anchor_offset = ctl.offset_now().copy()
        self.anchors.append({"segment": seg.index, "row": seg.row, "anchor_type": seg.anchor_type,
                             "anchor_benches": list(seg.anchor_benches), "frames": conf.count})
        ctl.event(f"segment {seg.index + 1} anchor confirmed: {seg.anchor_type} {seg.anchor_benches[0]}/"
                  f"{seg.anchor_benches[1]} of row {rp.row} in {conf.count} frames (init {ap.init}), vision offset "
                  f"{np.round(ctl.offset_now(), 2).tolist()} m")
        # the row check first, from where the anchor was confirmed, then one settle with the checked
        # offset: settling first flew to the neighbouring row's view point and back whenever the
        # labelling was one row off (PPA2 seed 2: every flight, 5.8-6.0 m out and 7.5-7.8 m on)
        if ctl._row_check is not None and not await self._row_check(ctl, rp, seg):
            return False
        legs = segment_legs(seg, self.rplan.closeups)
        wps = seg.waypoints
        kinds = [(a.kind, b.kind) for a, b in zip(wps[:-1], wps[1:])
                 if np.linalg.norm(np.subtract(b.position_m, a.position_m)) > 1e-6]
        # the first dive straight from the anchor (`ReinspectionParams.dive_from_anchor`): it leaves from
        # where the anchor was confirmed and checked (held there, the gap in view), not from the anchor
        # view point: settling there first flew the offset's correction and then the dive (PPA2 seed 2:
        # 4.2 m and 2.0 m of settles at the two anchors)
        direct = bool(kinds) and kinds[0] == ("anchor", "closeup")
        if not direct and not await ctl._settle_at(anchor, ctl.p.settle_speed_m_s):
            return False
        self._anchor_offset = ctl.offset_now().copy()
        # 3. the legs
        ki = 0
        for leg in legs:
            if sh.abort is not None:
                return False
            if isinstance(leg, Hold):
                if not await self._hold(ctl, leg.closeup):
                    return False
                continue
            a_kind, b_kind = kinds[ki]
            ki += 1
            if _pass_leg(a_kind, b_kind):
                ctl.pipeline.frame_hook = None
                if not await self._pass(ctl, rp, leg):
                    return False
            else:
                if ctl.pipeline.frame_hook is None:
                    start = await self._settle_before_dive(ctl, rp, leg, here=direct and ki == 1)
                    moved = float(np.linalg.norm(ctl.offset_now() - self._anchor_offset))
                    if moved > 1.0:  # a pass association gone wrong shows as a jump of the offset
                        ctl.event(f"dive: the vision offset moved {moved:.2f} m since the anchor confirmation: the "
                                  f"pass association may be off, the close-ups may show the wrong modules",
                                  logging.WARNING)
                    ctl.pipeline.frame_hook = CloseupFrames(ctl.pipeline, ctl.offset_now(), start=start)
                    ctl.event(f"dive: association frozen, held pose from {ctl.pipeline.frame_hook.source}, vision "
                              f"offset {np.round(ctl.offset_now(), 2).tolist()} m held")
                ctl.set_phase(f"row {rp.row} dive")
                await self._attitude(ctl, leg.yaw_deg, leg.gimbal_pitch_deg)
                if not await ctl._goto(leg.end_m, leg.speed_m_s, f"dive leg to {np.round(leg.end_m, 1).tolist()}",
                                       tol_m=0.3):
                    return False
        ctl.pipeline.frame_hook = None
        sh.target_model_m = np.asarray(seg.end_m, float)
        ctl.set_phase(f"row {rp.row} segment {seg.index + 1} done")
        return True

    async def _row_check(self, ctl, rp, seg: SegmentPlan) -> bool:
        """Which row the segment's anchor association labelled: the controller's `AnchorRowCheck`
        (`ControllerParams.row_check_*`, the same step as at a row's anchor in the main mission), at rest
        where the anchor was confirmed (``stay``: not on the anchor view point of the unchecked offset).
        The caller then settles on the anchor view point with the checked offset. False only when the
        mission was aborted meanwhile."""
        rec = {"segment": seg.index}
        self.row_checks.append(rec)
        return await ctl._row_check.run(ctl, rp, f"segment {seg.index + 1} row check", rec, stay=True)

    async def _settle_before_dive(self, ctl, rp, leg: RowTrack, frames: int = 2, timeout_s: float = 6.0,
                                  here: bool = False):
        """Stop on the pass point (`here`: where the vehicle is, the anchor's dive) and wait for `frames`
        accepted, plausible PnP poses taken at rest (bounded): the dive's odometry starts from the last of
        them. Measured in the flight test: the last PnP pose taken while moving along the pass was 0.3-0.5 m
        off along the row (up to half a module pitch at the close-up), at rest a few centimetres."""
        sh = ctl.sh
        ctl.set_phase(f"row {rp.row} pass settle")
        cam_v = ctl.cam_vehicle_now()
        sh.target_model_m = (np.asarray(cam_v, float) + ctl.offset_now() if here and cam_v is not None
                             else np.asarray(leg.start_m, float))
        t0 = time.monotonic()
        last = sh.last_result.frame if sh.last_result is not None else -1
        n = 0
        while time.monotonic() - t0 < timeout_s and n < frames:
            if sh.abort is not None:
                return
            await asyncio.sleep(0.05)
            r = sh.last_result
            L = ctl.vehicle.latest
            speed = float(np.linalg.norm([L.vn_m_s, L.ve_m_s, L.vd_m_s])) if math.isfinite(L.vn_m_s) else 0.0
            if r is None or r.frame == last:
                continue
            last = r.frame
            if speed < 0.15 and r.estimate.status == "pnp" and r.plausible:
                n += 1
        if n < frames:
            ctl.event(f"dive: only {n} accepted PnP poses at rest within {timeout_s:g} s; the odometry starts "
                      f"from the last accepted one", logging.WARNING)
        # the odometry's start: the position consistent with the held (gimbal) attitude, from the
        # last processed frame's correspondences (else the last accepted PnP pose)
        a, r = ctl.pipeline.last_association, sh.last_result
        if a is None or r is None or a.frame != r.frame or r.estimate.status != "pnp" or not r.plausible:
            return None
        tel = ctl.tel_hist.at(r.t_s)
        rot = ctl.pipeline.localizer.telemetry_to_model(tel)[2] if tel is not None else None
        if rot is None or a.world_m is None or len(a.world_m) < 3:
            return None
        c = position_with_attitude(ctl.pipeline.cam, rot, a.image_px, a.world_m)
        if c is None or np.linalg.norm(c - r.estimate.pose.position_m) > 2.0:
            return None
        return (r.t_s, c)

    async def _attitude(self, ctl, yaw_deg: float, pitch_deg: float) -> None:
        await set_attitude(ctl, yaw_deg, pitch_deg)

    async def _pass(self, ctl, rp, leg: RowTrack) -> bool:
        """A pass leg, flown like a row (vision closed loop, patches on)."""
        sh = ctl.sh
        await self._attitude(ctl, leg.yaw_deg, leg.gimbal_pitch_deg)
        ctl.set_phase("inspect")
        speed = ctl.paced_speed_m_s(leg.speed_m_s)
        ok = await ctl._follow_track(leg, speed, f"pass leg of row {rp.row}")
        sh.target_model_m = np.asarray(leg.end_m, float)
        ctl._limiter.reset(ctl._limiter._last)
        sh.follower = None
        return ok

    async def _hold(self, ctl, c: CloseupPlan) -> bool:
        sh = ctl.sh
        ctl.set_phase(f"row {c.row} close-up {c.module_id}")
        await self._attitude(ctl, c.yaw_deg, c.gimbal_pitch_deg)
        vp = np.asarray(c.viewpoint_m, float)
        if not await ctl._goto(vp, ctl.cfg.planner.transit_speed_m_s, f"close-up {c.module_id}", tol_m=0.3):
            return False
        hook = ctl.pipeline.frame_hook
        if hook is None:
            hook = ctl.pipeline.frame_hook = CloseupFrames(ctl.pipeline, ctl.offset_now())
        hook.best = hook.best_valid = None
        h = CloseupHold(c)
        # CloseupHold runs on the frame time base (monotonic, like the frames' t_s)
        t_start = time.monotonic()
        h.start(t_start)
        hook.hold = h
        sh.save_patches = True
        try:
            while True:
                if sh.abort is not None:
                    return False
                st = h.state(time.monotonic())
                if st in ("done", "timeout"):
                    break
                sh.target_model_m = vp
                await asyncio.sleep(0.1)
        finally:
            hook.hold = None
            sh.save_patches = False
        held = time.monotonic() - t_start
        rec = self._record(c, hook.best if st == "done" else None, hook.best_valid, st,
                           "" if st == "done" else h.last_reason, held)
        if st == "done":
            ctl.event(f"close-up {c.module_id}: saved (frame {rec.frame}, GSD {rec.gsd_mm_px:.2f} <= "
                      f"{c.gsd_target_mm_px:g} mm/px, view {rec.view_angle_deg:.1f} deg) after {held:.1f} s")
        else:
            ctl.event(f"close-up {c.module_id}: timeout after {held:.1f} s ({h.last_reason}; best GSD "
                      f"{h.best_gsd_mm_px:.2f} mm/px): reported missing", logging.WARNING)
        return True

    def _record(self, c: CloseupPlan, done, best_valid, state: str, reason: str, held_s: float = 0.0) -> CloseupRecord:
        fq = done or best_valid
        q = fq[1] if fq is not None else None
        rec = CloseupRecord(c.module_id, c.segment, c.order, state, done is not None, fq[0] if fq else -1,
                            round(held_s, 2), q.gsd_mm_px if q else math.nan, c.gsd_target_mm_px,
                            q.view_angle_deg if q else math.nan, q.distance_m if q else math.nan, c.gsd_mm_px, reason)
        self.records[c.module_id] = rec
        return rec

    # ------------------------------------------------------------------ outputs
    def finish(self) -> dict:
        """Write closeups.csv; the summary's re-inspection fields."""
        rows = [self.records.get(c.module_id) or self._record(c, None, None, "skipped", "not flown")
                for c in self.rplan.closeups]
        with open(self.run_dir / "closeups.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=CLOSEUP_FIELDS)
            w.writeheader()
            for r in rows:
                w.writerow({f: (f"{getattr(r, f):.3f}" if isinstance(getattr(r, f), float) else getattr(r, f))
                            for f in CLOSEUP_FIELDS})
        pl = self.rplan.plan
        return {"reinspection": {
            "targets": len(self.rplan.targets), "closeups_planned": len(self.rplan.closeups),
            "closeups_saved": sum(r.saved for r in rows),
            "closeups_refused_by_plan": [r.module_id for r in self.rplan.refusals],
            "segments": [{"index": s.index, "row": s.row, "benches": list(s.benches), "anchor_type": s.anchor_type,
                          "anchor_benches": list(s.anchor_benches)} for s in self.rplan.segments],
            "anchors_confirmed": self.anchors,
            "row_checks": self.row_checks,
            "plan_distance_m": round(pl.total_distance_m, 1)}}


def closeup_truth(run_dir: Path, match_px: float = 20.0) -> dict[str, bool]:
    """Sim only: per close-up (closeups.csv, saved ones) whether the detection its patch was cut from
    is the image of that very module: the nearest true module centre is that module's, and the
    detection's centre lies within `match_px` of it (as `truth_check`) or inside its true outline.

    The outline, because a close-up module is ~20x the size of a pass module (470 px tall at 6 m on
    PPA2 against ~25 px): a detection missing a tenth of it (431 of 470 px) has its centre 20 px
    off, which the pass frames' 20 px rule alone counted as another module."""
    run_dir = Path(run_dir)
    vis_path = run_dir / "flight" / "truth" / "visible.csv"
    cu = run_dir / "closeups.csv"
    if not vis_path.exists() or not cu.exists():
        return {}
    with open(cu) as fh:
        want = {(int(r["frame"]), r["module_id"]) for r in csv.DictReader(fh) if r["saved"] == "True"}
    frames = {f for f, _ in want}
    vis: dict[int, dict[str, np.ndarray]] = {}
    with open(vis_path) as fh:
        for r in csv.DictReader(fh):
            f = int(r["frame"])
            if f in frames:
                c = np.array([float(r[k]) for k in ("u0", "v0", "u1", "v1", "u2", "v2", "u3", "v3")]).reshape(4, 2)
                vis.setdefault(f, {})[r["module_id"]] = c
    out = {mid: False for _, mid in want}
    with open(run_dir / "detections.jsonl") as fh:
        for line in fh:
            d = json.loads(line)
            f = int(d["frame"])
            if f not in frames or not vis.get(f):
                continue
            ids = list(vis[f])
            quads = [vis[f][i] for i in ids]
            cs = np.array([q.mean(axis=0) for q in quads])
            for m in d["modules"]:
                if (f, m.get("module_id")) not in want:
                    continue
                c = np.asarray(m["corners_px"], float).mean(axis=0)
                dist = np.linalg.norm(cs - c, axis=1)
                k = int(np.argmin(dist))
                inside = cv2.pointPolygonTest(quads[k].astype(np.float32).reshape(-1, 1, 2),
                                              (float(c[0]), float(c[1])), False) >= 0
                out[m["module_id"]] = bool(ids[k] == m["module_id"] and (dist[k] <= match_px or inside))
    return out


def _flown_steps(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """The flown path between consecutive telemetry.csv samples (finite rows only): each step's
    mid time [s] and length [m], the speed integrated by the trapezoid rule (the GNSS positions'
    noise would add to a position sum)."""
    with open(Path(run_dir) / "telemetry.csv") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["t_s"]) for r in rows])
    v = np.array([[float(r["vn_m_s"]), float(r["ve_m_s"]), float(r["vd_m_s"])] for r in rows]).reshape(-1, 3)
    ok = np.isfinite(t) & np.isfinite(v).all(axis=1)
    t, sp = t[ok], np.linalg.norm(v[ok], axis=1)
    return 0.5 * (t[1:] + t[:-1]), 0.5 * (sp[1:] + sp[:-1]) * np.diff(t)


def flown_distance_m(run_dir: Path) -> float:
    """Length of the flown path: the run's telemetry.csv velocities integrated (`_flown_steps`) [m]."""
    return float(_flown_steps(run_dir)[1].sum())


FLIGHT_PHASES = ("takeoff", "transit", "anchor", "closed_loop", "return")


def flight_phase(state: str) -> str | None:
    """The distance group of a controller state (events.log ``state -> ...``): "takeoff", "transit"
    (GNSS transits to the anchors), "anchor" (confirmation, row check, settling on the anchor view
    point), "closed_loop" (pass, dives, close-ups, row ends), "return" (the return home and the landing);
    None before the take-off."""
    if state == "preflight":
        return None
    if state == "takeoff":
        return "takeoff"
    if state.startswith(("transit home", "return", "landing")):
        return "return"
    if state.startswith("transit"):
        return "transit"
    if state.startswith("anchor"):
        return "anchor"
    return "closed_loop"


def flown_by_phase_m(run_dir: Path) -> dict[str, float]:
    """The flown distance (`flown_distance_m`) split by `flight_phase` of the controller state at each
    telemetry sample (events.log and telemetry.csv share the run's clock) [m]."""
    starts, phases = [], []
    with open(Path(run_dir) / "events.log") as fh:
        for line in fh:
            head, sep, state = line.partition(" state -> ")
            if sep and "t=" in head:
                starts.append(float(head.split("t=")[1]))
                phases.append(flight_phase(state.strip()))
    tm, d = _flown_steps(run_dir)
    out = {k: 0.0 for k in FLIGHT_PHASES}
    if not len(d) or not starts:
        return out
    k = np.searchsorted(np.asarray(starts), tm, side="right") - 1
    for i, dist in zip(k, d):
        ph = phases[i] if i >= 0 else None
        if ph is not None:
            out[ph] += float(dist)
    return {key: round(v, 1) for key, v in out.items()}

"""Flying a targeted re-inspection plan (docs/reinspection.md, "For the mission controller").

`ReinspectionFlight` is installed on the `MissionController` (``ctl.reinspection``) by
`execute` when the run has a `ReinspectionPlan`; the controller's `_fly_row` then hands every
`RowPlan` of the plan (one per segment, same index and flight order) to `fly_row`:

1. GNSS transit to the segment's anchor view point (climb first, as for a row);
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
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from inspector.camera import project_points
from inspector.errors import InspectorError, VehicleError
from inspector.estimation.localizer import PoseEstimate
from inspector.mission.guidance import RowTrack
from inspector.mission.inspection import AnchorConfirmation, FrameResult, RowGeometryMetrics
from inspector.mission.reinspection import (CloseupHold, CloseupPlan, Hold, ReinspectionPlan, SegmentPlan,
                                            segment_association_params, segment_legs, write_reinspection)
from inspector.types import Detections, Pose
from inspector.vision.patches import module_patch

log = logging.getLogger("inspector.mission")

CLOSEUP_FIELDS = ("module_id", "segment", "order", "state", "saved", "frame", "hold_s", "gsd_mm_px",
                  "gsd_target_mm_px", "view_angle_deg", "distance_m", "planned_gsd_mm_px", "reason")


class SegmentAnchorConfirmation(AnchorConfirmation):
    """The segment's planned anchor seen, associated and localized in N of the last 2N frames.

    For a "bench_gap" segment a frame counts when the association reports the labelled gap with
    ``(bench_a, bench_b) == anchor_benches`` (`FrameResult.gaps`), the localizer accepted a PnP
    pose and it agrees with GNSS (`plausible`); for a "bench_end" segment the bench end, as
    `AnchorConfirmation`.
    """

    def __init__(self, frames_needed: int, anchor_type: str, anchor_benches: tuple[int, int],
                 window: int | None = None) -> None:
        super().__init__(frames_needed, window)
        if anchor_type not in ("bench_gap", "bench_end"):
            raise InspectorError(f"segment anchor_type {anchor_type!r} is not 'bench_gap' or 'bench_end'")
        self.anchor_type = anchor_type
        self.anchor_benches = (int(anchor_benches[0]), int(anchor_benches[1]))

    def update(self, r: FrameResult) -> bool:
        if self.anchor_type == "bench_end":
            return super().update(r)
        self.n_seen += 1
        seen = any((a, b) == self.anchor_benches for a, b in r.gaps)
        ok = bool(seen and r.estimate.status == "pnp" and r.plausible)
        self._recent = (self._recent + [ok])[-self.window:]
        return self.confirmed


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
        if p.flight is not None:
            p.flight.add_frame(frame.index, frame.t_s, img)
            tr = frame.truth
            if tr is not None:
                p.flight.add_truth_pose(frame.index, frame.t_s, tr.pose_model)
                p.flight.add_visible(frame.index, tr.visible_ids, tr.visible_corners_px)
                p.flight.add_gaps(frame.index, tr.gaps)
        p.n_frames += 1
        t2 = time.perf_counter()
        return FrameResult(frame.index, frame.t_s, est, len(dets.modules), sum(1 for i in ids if i), False, "frozen",
                           written, gnss, (t1 - t0) * 1e3, (t2 - t0) * 1e3)


@dataclass(frozen=True, slots=True)
class RowHypothesis:
    """One row labelling of the anchor association: every associated module moved to row ``row + shift``
    (same bench, line and column) and the camera pose that explains that labelling, scored on a
    check frame against the whole plant.

    shift : rows [-]; pose : PnP pose of the anchor frame with the shifted labels (T_world_from_cam)
    position_held_m : the camera position that explains the shifted labels with the telemetry attitude
        held (`position_with_attitude`): what a pose built from the telemetry attitude needs [m]
    n_predicted : plant modules projected inside the check frame (margin applied)
    n_hit : of those, with a detection centre within `match_frac` of their projected size
    n_detected : detections of the check frame; n_explained : of those, next to a projected module
    """

    shift: int
    pose: Pose
    position_held_m: np.ndarray
    n_predicted: int = 0
    n_hit: int = 0
    n_detected: int = 0
    n_explained: int = 0

    @property
    def score(self) -> float:
        """(hits + explained detections) / (predicted + detected) [-]; 0 when nothing was seen."""
        n = self.n_predicted + self.n_detected
        return (self.n_hit + self.n_explained) / n if n else 0.0


class RowCheck:
    """Which row the anchor association really labelled: decided by the plant's edge.

    The rows of a plant repeat across the row pitch, and bench gaps sit at the same columns in every
    row, so an association started from GNSS picks the neighbouring row when the GNSS + model error
    across the row exceeds half the row pitch (PPA2, sim seed 2: 5.0 m across a 7.45 m pitch; the
    segment anchored on the gap of row 0 and every id was one row off), and nothing in the anchor
    frame tells: the labelling shifted by one row and its PnP pose explain that frame equally well.
    Only a view that holds the ground beyond the outermost row tells them apart: a wrong labelling
    predicts modules on empty ground, or leaves detected modules without a model module.

    `hypotheses` builds, from the anchor frame's correspondences, the pose of each labelling shifted
    by `shifts` rows; `score` counts, on a check frame (a steep gimbal pitch from the same spot), how
    well every plant module projected with a hypothesis' pose matches the detections and vice versa;
    `decide` returns the shift to apply: 0 unless another labelling scores `min_gain` better and
    leaves at most `max_miss_ratio` of the mismatches (1 - score) of the association as it is.

    Parameters
    ----------
    plant : model plant; cam : camera model; row : the inspected row
    shifts : candidate row shifts [-]; margin_frac : image margin (fraction of the width) for the
        predicted modules; match_frac : a match lies within this fraction of the projected module's
        shorter side [-]; min_points : correspondences needed for a PnP pose [-]
    min_gain : score advantage needed to change the labelling [-]
    max_miss_ratio : and the mismatches it may leave, relative to the current labelling's [-]. Measured
        on PPA2 (U-Net, 6 check frames at -72/-46 deg, seed 2, the ids one row off): 0.83 against 0.72,
        i.e. 0.61 of the mismatches; synthetic tests 0.45-0.5; without an edge in view, equal scores.
    """

    def __init__(self, plant, cam, row: int, shifts: tuple[int, ...] = (-1, 0, 1), margin_frac: float = 0.03,
                 match_frac: float = 0.5, min_points: int = 6, min_gain: float = 0.05,
                 max_miss_ratio: float = 0.75) -> None:
        if 0 not in shifts:
            raise InspectorError(f"RowCheck: shifts {shifts} must contain 0 (the association as it is)")
        if not 0.0 < match_frac <= 1.0 or min_gain <= 0.0 or not 0.0 < max_miss_ratio < 1.0:
            raise InspectorError(f"RowCheck: match_frac {match_frac} must be in (0, 1], min_gain {min_gain} > 0, "
                                 f"max_miss_ratio {max_miss_ratio} in (0, 1)")
        self.plant, self.cam, self.row = plant, cam, int(row)
        rows = set(int(r) for r in plant.row_ids())
        self.shifts = tuple(int(k) for k in shifts if int(row) + int(k) in rows)
        self.margin_frac, self.match_frac = float(margin_frac), float(match_frac)
        self.min_points, self.min_gain, self.max_miss_ratio = int(min_points), float(min_gain), float(max_miss_ratio)
        self._ids = set(plant.ids)

    def _moved(self, module_id: str, shift: int) -> str | None:
        parts = module_id.split("-")
        if shift == 0:
            return module_id
        if len(parts) != 4 or int(parts[0]) != self.row:
            return None
        mid = "-".join([str(self.row + shift)] + parts[1:])
        return mid if mid in self._ids else None

    def hypotheses(self, ids, image_px, world_m, r_tel: np.ndarray) -> list[RowHypothesis]:
        """The anchor frame's correspondences (point ids, pixels, model points) relabelled per shift;
        a hypothesis per shift with at least `min_points` relabelled points and a pose: the position
        that explains them with the telemetry attitude `r_tel` held (`position_with_attitude`), then
        refined (Levenberg-Marquardt) from there. A free PnP of two nearly straight lines of module
        centres falls into the planar ambiguity (8 m off in the synthetic test)."""
        import cv2

        px = np.asarray(image_px, float).reshape(-1, 2)
        X = np.asarray(world_m, float).reshape(-1, 3)
        ids = list(ids)
        if len(ids) != len(px) or len(px) != len(X):
            raise InspectorError(f"RowCheck.hypotheses: {len(ids)} ids, {len(px)} pixels, {len(X)} points")
        out = []
        for k in self.shifts:
            keep, pts = [], []
            for i, mid in enumerate(ids):
                new = self._moved(mid, k) if mid else None
                if new is None:
                    continue
                d = self.plant.centers_m[self.plant.index(new)] - self.plant.centers_m[self.plant.index(mid)]
                keep.append(i)
                pts.append(X[i] + d)
            if len(keep) < self.min_points:
                continue
            w = np.array(pts, float).reshape(-1, 1, 3)
            im = px[keep].reshape(-1, 1, 2)
            c = position_with_attitude(self.cam, r_tel, px[keep], w.reshape(-1, 3))
            if c is None:
                continue
            r_cw = np.asarray(r_tel, float).T
            rvec, _ = cv2.Rodrigues(r_cw)
            tvec = (-r_cw @ c).reshape(3, 1)
            rvec, tvec = cv2.solvePnPRefineLM(w, im, self.cam.k, self.cam.dist_array, rvec, tvec)
            out.append(RowHypothesis(k, Pose.from_opencv(rvec, tvec), np.asarray(c, float)))
        return out

    def score(self, pose: Pose, det_centers_px) -> tuple[int, int, int, int]:
        """(n_predicted, n_hit, n_detected, n_explained) of a check frame seen from `pose`."""
        c = np.asarray(det_centers_px, float).reshape(-1, 2)
        uv, depth = project_points(self.cam, pose, self.plant.corners_m.reshape(-1, 3))
        uv, depth = uv.reshape(-1, 4, 2), depth.reshape(-1, 4)
        front = (depth > 0).all(axis=1)
        uv = uv[front]
        if not len(uv):
            return 0, 0, len(c), 0
        ctr = uv.mean(axis=1)
        side = np.minimum(np.linalg.norm(uv[:, 1] - uv[:, 0], axis=1), np.linalg.norm(uv[:, 3] - uv[:, 0], axis=1))
        tol = self.match_frac * side
        m = self.margin_frac * self.cam.width
        inside = ((ctr[:, 0] > m) & (ctr[:, 0] < self.cam.width - m) & (ctr[:, 1] > m)
                  & (ctr[:, 1] < self.cam.height - m))
        if not len(c):
            return int(inside.sum()), 0, 0, 0
        d = np.linalg.norm(ctr[:, None, :] - c[None, :, :], axis=2)
        n_hit = int((inside & (d.min(axis=1) <= tol)).sum())
        n_expl = int((d <= tol[:, None]).any(axis=0).sum())
        return int(inside.sum()), n_hit, len(c), n_expl

    @staticmethod
    def moved_pose(h: RowHypothesis, r_tel_a: np.ndarray, r_tel_b: np.ndarray, moved_m) -> Pose:
        """The hypothesis' pose carried from the anchor frame (telemetry attitude `r_tel_a`) to a check
        frame (attitude `r_tel_b`, camera moved by `moved_m` [m] in between): the attitude error of the
        anchor frame (PnP against telemetry) is kept, the rotation follows the telemetry."""
        e = h.pose.r_world_from_cam @ np.asarray(r_tel_a, float).T
        return Pose(e @ np.asarray(r_tel_b, float), h.pose.position_m + np.asarray(moved_m, float).reshape(3))

    def scored(self, h: RowHypothesis, counts: tuple[int, int, int, int]) -> RowHypothesis:
        """`h` with one more check frame's counts (`score`) added."""
        return replace(h, n_predicted=h.n_predicted + counts[0], n_hit=h.n_hit + counts[1],
                       n_detected=h.n_detected + counts[2], n_explained=h.n_explained + counts[3])

    def decide(self, hyps: list[RowHypothesis]) -> RowHypothesis | None:
        """The labelling to use: the best-scoring one when it beats the association as it is (shift 0)
        by `min_gain`, else shift 0 (None when shift 0 has no hypothesis)."""
        cur = next((h for h in hyps if h.shift == 0), None)
        if cur is None:
            return None
        best = max(hyps, key=lambda h: h.score)
        if best.shift == 0 or best.score < cur.score + self.min_gain:
            return cur
        return best if 1.0 - best.score <= self.max_miss_ratio * (1.0 - cur.score) else cur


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


def position_with_attitude(cam, r_world_from_cam: np.ndarray, image_px: np.ndarray, world_m: np.ndarray) -> np.ndarray | None:
    """Camera position that best explains 2D-3D correspondences with the attitude held fixed (least
    squares: every ray from the camera centre through its pixel passes through its 3D point) [m].

    Used at the start of a dive: the PnP pose trades position against rotation (in the flight test
    0.45 m along the row against 1.8 deg); the dive holds the gimbal attitude, so its odometry must
    start from the position consistent with that attitude. None with fewer than 3 points.
    """
    from inspector.camera import undistort_pixels

    px = np.asarray(image_px, float).reshape(-1, 2)
    X = np.asarray(world_m, float).reshape(-1, 3)
    if len(px) < 3:
        return None
    u = undistort_pixels(cam, px)
    b = np.stack([(u[:, 0] - cam.cx) / cam.fx, (u[:, 1] - cam.cy) / cam.fy, np.ones(len(u))], axis=1)
    d = b @ np.asarray(r_world_from_cam, float).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = proj.sum(axis=0)
    if np.linalg.cond(A) > 1e6:
        return None
    return np.linalg.solve(A, np.einsum("nij,nj->i", proj, X))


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

    def __init__(self, rplan: ReinspectionPlan, plant, run_dir: Path,
                 row_check_tilts_deg: tuple[float, ...] = (-13.0, 13.0), row_check_frames: int = 3) -> None:
        if any(abs(t) > 45.0 for t in row_check_tilts_deg) or row_check_frames < 0:
            raise InspectorError(f"ReinspectionFlight: row_check_tilts_deg {row_check_tilts_deg} must be within "
                                 f"+-45 deg, row_check_frames {row_check_frames} >= 0 (0: no row check)")
        self.rplan, self.plant = rplan, plant
        self.row_check_tilts_deg = tuple(float(t) for t in row_check_tilts_deg)
        self.row_check_frames = int(row_check_frames) if self.row_check_tilts_deg else 0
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
        if anchor[2] > cur[2] + 0.5:
            if not await ctl._goto(np.array([cur[0], cur[1], anchor[2]]), ctl.cfg.planner.transit_speed_m_s,
                                   "climb to transit height"):
                return False
        if not await ctl._arrive(anchor, ctl.cfg.planner.transit_speed_m_s,
                                 f"anchor view point of segment {seg.index + 1}"):
            return False
        # 2. association from the planned anchor, confirmed visually (bounded search along the row)
        ap = segment_association_params(seg)
        ctl.pipeline.start_row(rp, init=ap.init)
        what = (f"bench gap {seg.anchor_benches[0]}/{seg.anchor_benches[1]}" if seg.anchor_type == "bench_gap"
                else f"bench end of bench {seg.anchor_benches[0]}")
        ctl.set_phase(f"anchor segment {seg.index + 1}")
        ctl.monitor.set_vision_required(False)
        conf = SegmentAnchorConfirmation(ctl.p.anchor_frames, seg.anchor_type, seg.anchor_benches)
        if not await ctl._confirm_anchor(rp, anchor, conf, ap.init, f"segment {seg.index + 1}: {what}",
                                         f"segment {seg.index + 1}: {what} of row {rp.row}"):
            return False
        self._anchor_offset = ctl.offset_now().copy()
        self.anchors.append({"segment": seg.index, "row": seg.row, "anchor_type": seg.anchor_type,
                             "anchor_benches": list(seg.anchor_benches), "frames": conf.count})
        ctl.event(f"segment {seg.index + 1} anchor confirmed: {seg.anchor_type} {seg.anchor_benches[0]}/"
                  f"{seg.anchor_benches[1]} of row {rp.row} in {conf.count} frames (init {ap.init}), vision offset "
                  f"{np.round(ctl.offset_now(), 2).tolist()} m")
        if not await ctl._settle_at(anchor):
            return False
        if self.row_check_frames and not await self._row_check(ctl, rp, seg):
            return False
        self._anchor_offset = ctl.offset_now().copy()
        # 3. the legs
        legs = segment_legs(seg, self.rplan.closeups)
        wps = seg.waypoints
        kinds = [(a.kind, b.kind) for a, b in zip(wps[:-1], wps[1:])
                 if np.linalg.norm(np.subtract(b.position_m, a.position_m)) > 1e-6]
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
                    start = await self._settle_before_dive(ctl, rp, leg)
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
        """Which row the anchor association labelled (`RowCheck`), from the anchor view point at rest.

        Frame A: the last associated frame with an accepted PnP pose; its correspondences give a pose
        per row labelling (this row, the neighbours). Then the gimbal pitches by each of
        `row_check_tilts_deg` from the pass pitch (down: the ground in front of the nearer rows; up:
        the rows beyond and the ground past them; the plant's edges show there), the association frozen
        (`CloseupFrames`, detector only), and `row_check_frames` frames at each pitch score every
        labelling against the whole plant. (At -88 deg the U-Net finds no PPA2 module at all; at the
        pass pitch -59 deg the edges lie just outside the image.) The gimbal returns to the pass pitch, and the association
        restarts seeded from the chosen labelling's pose (the tilt moved the image under the tracks),
        with the vision offset it implies. An offset beyond `max_offset_m` (the GNSS + model budget,
        there to keep a neighbouring row out) is allowed from then on, with 1.5 m of margin: the row is
        now checked against the plant edge. False only when the mission was aborted meanwhile.
        """
        sh, pipe = ctl.sh, ctl.pipeline
        what = f"segment {seg.index + 1} row check"
        rec = {"segment": seg.index, "frames": 0, "scores": {}, "shift": 0, "reason": ""}
        self.row_checks.append(rec)
        a = r = None
        t0 = time.monotonic()
        while time.monotonic() - t0 < 4.0:
            if sh.abort is not None:
                return False
            a_, r_ = pipe.last_association, sh.last_result
            if (a_ is not None and r_ is not None and a_.frame == r_.frame and r_.estimate.status == "pnp"
                    and a_.world_m is not None and len(a_.world_m) >= 6):
                a, r = a_, r_
                break
            await asyncio.sleep(0.05)
        tel_a = ctl.tel_hist.at(r.t_s) if r is not None else None
        r_tel_a = pipe.localizer.telemetry_to_model(tel_a)[2] if tel_a is not None else None
        chk = RowCheck(self.plant, pipe.cam, rp.row)
        hyps = chk.hypotheses(a.module_ids, a.image_px, a.world_m, r_tel_a) if r_tel_a is not None else []
        if len(hyps) < 2 or not any(h.shift == 0 for h in hyps):
            rec["reason"] = "no associated frame with a pose" if not hyps else "no neighbouring row labelling"
            ctl.event(f"{what}: skipped ({rec['reason']})", logging.WARNING if not hyps else logging.INFO)
            return True
        hook = pipe.frame_hook = CloseupFrames(pipe, ctl.offset_now())
        n, last = 0, -1
        pitches = [round(min(0.0, max(-90.0, rp.gimbal_pitch_deg + t)), 1) for t in self.row_check_tilts_deg]
        try:
            for pitch in pitches:
                await self._attitude(ctl, rp.yaw_deg, pitch)
                t0, n_here = time.monotonic(), 0
                while time.monotonic() - t0 < 8.0 and n_here < self.row_check_frames:
                    if sh.abort is not None:
                        return False
                    sh.target_model_m = np.asarray(rp.anchor_view_m, float)
                    await asyncio.sleep(0.05)
                    fr = hook.last
                    if fr is None or fr[0] == last:
                        continue
                    last = fr[0]
                    _, t_s, dets, tel = fr
                    if tel is None or not abs(tel.gimbal_pitch_deg - pitch) <= 1.0:
                        continue  # the gimbal is still moving
                    r_tel_b = pipe.localizer.telemetry_to_model(tel)[2]
                    moved = ctl.tel_hist.displacement_enu_m(r.t_s, t_s)
                    if r_tel_b is None or moved is None:
                        continue
                    centers = [d.center_px for d in dets.modules]
                    hyps = [chk.scored(h, chk.score(chk.moved_pose(h, r_tel_a, r_tel_b, moved), centers))
                            for h in hyps]
                    n_here += 1
                n += n_here
            await self._attitude(ctl, rp.yaw_deg, rp.gimbal_pitch_deg)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 10.0:  # back at the pass pitch before the association restarts
                if sh.abort is not None:
                    return False
                await asyncio.sleep(0.05)
                fr = hook.last
                if fr is not None and fr[3] is not None and abs(fr[3].gimbal_pitch_deg - rp.gimbal_pitch_deg) <= 1.0:
                    break
        finally:
            pipe.frame_hook = None
        rec["frames"] = n
        rec["scores"] = {h.shift: round(h.score, 3) for h in hyps}
        best = chk.decide(hyps) if n else next(h for h in hyps if h.shift == 0)
        rec["shift"] = best.shift
        scores = ", ".join(f"{h.shift:+d}: {h.score:.2f}" for h in hyps)
        if best.shift:
            ctl.event(f"{what}: the association labelled row {rp.row + best.shift} as row {rp.row} (scores per "
                      f"row shift {scores}, {n} frames at gimbal pitch {pitches} deg): ids moved "
                      f"{best.shift:+d} row, vision offset corrected", logging.WARNING)
        else:
            ctl.event(f"{what}: row {rp.row} confirmed (scores per row shift {scores}, {n} frames at gimbal pitch "
                      f"{pitches} deg)" if n else f"{what}: no check frame; association kept",
                      logging.INFO if n else logging.WARNING)
        # restart the association seeded from the chosen labelling's pose (dead-reckoned from frame A)
        pipe.start_row(rp, init="none")
        pipe._anchored = True
        pipe.confirm_anchor()
        # the seeds project the model with the telemetry attitude: the position must be the one that
        # explains frame A with that attitude (the PnP pose trades position against rotation)
        pipe._ref = (r.t_s, Pose(r_tel_a, best.position_held_m))
        if r.cam_vehicle_m is not None:
            off = best.position_held_m - np.asarray(r.cam_vehicle_m, float)
            ctl.offset.reset(off)
            need = float(np.linalg.norm(off)) + 1.5
            if best.shift and need > ctl.p.max_offset_m:
                ctl.event(f"{what}: vision offset {np.round(off, 2).tolist()} m ({np.linalg.norm(off):.1f} m) is beyond "
                          f"the {ctl.p.max_offset_m:g} m GNSS + model budget; with the row checked, offsets up to "
                          f"{need:.1f} m are plausible from now on", logging.WARNING)
                ctl.p = replace(ctl.p, max_offset_m=need)
                pipe.max_offset_m = need
        # wait for the seeded association to give accepted poses again (bounded)
        t0, k, last = time.monotonic(), 0, -1
        while time.monotonic() - t0 < 8.0 and k < 2:
            if sh.abort is not None:
                return False
            sh.target_model_m = np.asarray(rp.anchor_view_m, float)
            await asyncio.sleep(0.05)
            rr = sh.last_result
            if rr is None or rr.frame == last:
                continue
            last = rr.frame
            k += int(rr.estimate.status == "pnp" and rr.plausible)
        if k < 2:
            ctl.event(f"{what}: the re-seeded association gave {k} accepted poses in 8 s", logging.WARNING)
        if best.shift:  # the anchor view point, with the corrected offset
            return await ctl._settle_at(np.asarray(rp.anchor_view_m, float))
        return True

    async def _settle_before_dive(self, ctl, rp, leg: RowTrack, frames: int = 2, timeout_s: float = 6.0):
        """Stop on the pass point and wait for `frames` accepted, plausible PnP poses taken at rest
        (bounded): the dive's odometry starts from the last of them. Measured in the flight test: the
        last PnP pose taken while moving along the pass was 0.3-0.5 m off along the row (up to half
        a module pitch at the close-up), at rest a few centimetres."""
        sh = ctl.sh
        ctl.set_phase(f"row {rp.row} pass settle")
        sh.target_model_m = np.asarray(leg.start_m, float)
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
        ctl.sh.yaw_deg = float(yaw_deg) % 360.0
        ctl.sh.gimbal_pitch_deg = float(pitch_deg)
        try:
            await ctl.vehicle.set_gimbal(float(pitch_deg), 0.0)
        except VehicleError as e:
            ctl.event(f"gimbal command failed: {e}", logging.WARNING)
            if "no gimbal" in str(e):
                ctl._fixed_mount = True

    async def _pass(self, ctl, rp, leg: RowTrack) -> bool:
        """A pass leg, flown like a row (vision closed loop, patches on)."""
        sh = ctl.sh
        await self._attitude(ctl, leg.yaw_deg, leg.gimbal_pitch_deg)
        ctl.set_phase("inspect")
        speed = min(leg.speed_m_s, ctl.cfg.planner.max_move_per_frame_m * max(sh.proc_fps, 0.5))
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
    is the image of that very module (nearest truth quad centre within `match_px`, as `truth_check`)."""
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
                vis.setdefault(f, {})[r["module_id"]] = c.mean(axis=0)
    out = {mid: False for _, mid in want}
    with open(run_dir / "detections.jsonl") as fh:
        for line in fh:
            d = json.loads(line)
            f = int(d["frame"])
            if f not in frames or not vis.get(f):
                continue
            ids = list(vis[f])
            cs = np.array([vis[f][i] for i in ids])
            for m in d["modules"]:
                if (f, m.get("module_id")) not in want:
                    continue
                dist = np.linalg.norm(cs - np.asarray(m["corners_px"], float).mean(axis=0), axis=1)
                k = int(np.argmin(dist))
                out[m["module_id"]] = bool(dist[k] <= match_px and ids[k] == m["module_id"])
    return out


def flown_distance_m(run_dir: Path) -> float:
    """Length of the flown path: the run's telemetry.csv velocities integrated (trapezoid; the
    GNSS positions' noise would add to a position sum) [m]."""
    with open(Path(run_dir) / "telemetry.csv") as fh:
        rows = list(csv.DictReader(fh))
    if len(rows) < 2:
        return 0.0
    t = np.array([float(r["t_s"]) for r in rows])
    v = np.array([[float(r["vn_m_s"]), float(r["ve_m_s"]), float(r["vd_m_s"])] for r in rows])
    ok = np.isfinite(t) & np.isfinite(v).all(axis=1)
    t, sp = t[ok], np.linalg.norm(v[ok], axis=1)
    return float((0.5 * (sp[1:] + sp[:-1]) * np.diff(t)).sum())

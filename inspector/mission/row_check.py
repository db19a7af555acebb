"""Which row the anchor association labelled: the row check at a row's (or segment's) anchor.

The rows of a plant repeat across the row pitch and an association started from GNSS takes the row
group nearest to where GNSS + the model put the inspected row; when the GNSS + model error across
the rows exceeds half the row pitch it labels the neighbouring row, and nothing in the anchor frame
tells (README, known gaps: "Row identity rests on GNSS"). `RowCheck` scores every row labelling of
the anchor association against the whole plant on check frames that hold a plant edge;
`AnchorRowCheck` is the flight step: at rest on the anchor view point the gimbal tilts down and up
from the pass pitch, the labellings are scored, a clearly better one replaces the association (ids
and vision offset), and the association restarts seeded from the checked pose. Used by the main
mission (`MissionController._fly_row`, after the anchor confirmation) and the re-inspection
(`ReinspectionFlight`, after each segment's anchor). docs/reinspection.md ("row check") and
docs/mission.md ("Row check at the anchor").
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, replace

import numpy as np

from inspector.camera import project_points
from inspector.errors import InspectorError, VehicleError
from inspector.types import Pose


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

    def in_doubt(self, hyps: list[RowHypothesis]) -> bool:
        """Another labelling scores above the association as it is, but not by enough for `decide`
        to change it: more check frames could settle it either way."""
        cur = next((h for h in hyps if h.shift == 0), None)
        if cur is None:
            return False
        best = max(hyps, key=lambda h: h.score)
        return best.shift != 0 and best.score > cur.score and self.decide(hyps) is cur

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


async def set_attitude(ctl, yaw_deg: float, pitch_deg: float) -> None:
    """Command the heading and the gimbal pitch [deg] of a `MissionController`; a vehicle without a
    gimbal ("no gimbal" in the error) marks the controller's camera as a fixed mount."""
    ctl.sh.yaw_deg = float(yaw_deg) % 360.0
    ctl.sh.gimbal_pitch_deg = float(pitch_deg)
    try:
        await ctl.vehicle.set_gimbal(float(pitch_deg), 0.0)
    except VehicleError as e:
        ctl.event(f"gimbal command failed: {e}", logging.WARNING)
        if "no gimbal" in str(e):
            ctl._fixed_mount = True


class AnchorRowCheck:
    """The row check as a flight step of a `MissionController`, at rest on the anchor view point
    right after the anchor confirmation.

    Frame A: the last associated frame with an accepted PnP pose; its correspondences give a pose per
    row labelling (`RowCheck.hypotheses`: this row, the neighbours). Then the gimbal pitches by each
    of `tilts_deg` from the pass pitch (down: the ground in front of the nearer rows; up: the rows
    beyond and the ground past them; the plant's edges show there), the association frozen
    (`CloseupFrames`, detector only, no patch), and `frames` frames at each pitch score every
    labelling against the whole plant. The gimbal returns to the pass pitch and the association
    restarts seeded from the chosen labelling's pose (the tilt moved the image under the tracks), with
    the vision offset it implies. An offset beyond the controller's `max_offset_m` (the GNSS + model
    budget, there to keep a neighbouring row out) is allowed from then on, with 1.5 m of margin: the
    row is now checked against the plant edge. Without a gimbal (`ctl._fixed_mount`) the camera
    cannot tilt and the check is skipped with one event.

    Parameters
    ----------
    plant : model plant
    tilts_deg : gimbal pitch offsets from the pass pitch, each within +-45 [deg]
    frames : check frames per tilt (>= 1) [-]
    min_gain, max_miss_ratio : `RowCheck.decide` [-]
    frame_a_s : wait for frame A at most [s]; tilt_s : at most per tilt [s]
    return_s : wait for the gimbal back at the pass pitch at most [s]
    reseed_s : wait for 2 accepted poses of the re-seeded association at most [s]
    pitch_tol_deg : a frame counts at a pitch when the gimbal telemetry is within this [deg]
    widen_factor : when the first sweep leaves the row in doubt (`RowCheck.in_doubt`: another row
        scores higher than the association's, but not by `min_gain` / `max_miss_ratio`), a second
        sweep at the tilts times this (clamped to [-90, 0] deg) adds its frames before deciding; 1 =
        never. Measured: the short-mission flight test (seed 2) kept the wrong row at -1: 0.785 /
        0: 0.74 after 6 frames at [-70, -44] deg, where another flight had -1: 0.86 / 0: 0.73 [-]
    """

    def __init__(self, plant, tilts_deg: tuple[float, ...] = (-13.0, 13.0), frames: int = 3,
                 min_gain: float = 0.05, max_miss_ratio: float = 0.75, frame_a_s: float = 4.0,
                 tilt_s: float = 8.0, return_s: float = 10.0, reseed_s: float = 8.0,
                 pitch_tol_deg: float = 1.0, widen_factor: float = 2.0) -> None:
        tilts = tuple(float(t) for t in tilts_deg)
        if not tilts or any(abs(t) > 45.0 for t in tilts) or int(frames) < 1:
            raise InspectorError(f"AnchorRowCheck: tilts_deg {tilts_deg} must be non-empty, each within +-45 deg; "
                                 f"frames {frames} >= 1")
        if min(frame_a_s, tilt_s, return_s, reseed_s, pitch_tol_deg) <= 0.0:
            raise InspectorError(f"AnchorRowCheck: frame_a_s {frame_a_s}, tilt_s {tilt_s}, return_s {return_s}, "
                                 f"reseed_s {reseed_s} s and pitch_tol_deg {pitch_tol_deg} must be > 0")
        self.plant = plant
        self.tilts_deg, self.frames = tilts, int(frames)
        self.min_gain, self.max_miss_ratio = float(min_gain), float(max_miss_ratio)
        self.frame_a_s, self.tilt_s, self.return_s, self.reseed_s = (float(frame_a_s), float(tilt_s),
                                                                     float(return_s), float(reseed_s))
        self.pitch_tol_deg = float(pitch_tol_deg)
        if widen_factor < 1.0:
            raise InspectorError(f"AnchorRowCheck: widen_factor {widen_factor} must be >= 1 (1: no second sweep)")
        self.widen_factor = float(widen_factor)

    def reach_m(self, row: int) -> float:
        """How far a labelling one row off moves the implied vision offset: the largest horizontal
        distance of a neighbouring row's bench centre from `row`'s axis (0 without neighbours) [m].

        An anchor whose offset is beyond the GNSS + model budget but within budget + reach may be the
        right row under a GNSS error larger than budgeted, or the wrong one under a smaller one; only
        this check can tell, so the anchor confirmation lets such frames count when it follows."""
        rows = self.plant.row_ids()
        axis = np.asarray(self.plant.row_axis(row), float)[:2]
        axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
        own = np.array([b.center_m for b in self.plant.benches(row)], float)[:, :2]
        reach = 0.0
        for n in (row - 1, row + 1):
            if n not in rows:
                continue
            for c in (np.asarray(b.center_m, float)[:2] for b in self.plant.benches(n)):
                d = c - own[np.argmin(np.linalg.norm(own - c, axis=1))]
                reach = max(reach, float(np.linalg.norm(d - (d @ axis) * axis)))
        return reach

    async def run(self, ctl, rp, what: str, rec: dict, stay: bool = False) -> bool:
        """Check the row of `rp` (a `RowPlan`: row, yaw, gimbal pitch, anchor view point) from where the
        vehicle holds. `rec` gets the outcome: frames, scores per shift, shift applied, reason (why it
        was skipped), pitches [deg], duration_s [s]. Events are prefixed with `what`. False only when
        the mission was aborted meanwhile.

        stay : hold the vehicle where it is during the tilts (its GNSS position: the offset is frozen
            there) instead of the anchor view point under the unchecked offset. The re-inspection's
            segments check from where the anchor was confirmed: a labelling one row off puts the
            anchor view point one row pitch away (PPA2 seed 2: 5.7 m), and settling there before the
            check meant flying there and back (docs/reinspection.md, "Row check before the settle").
            It also holds there, in the checked offset's frame, while the re-seeded association gives
            its first poses: the caller settles on the anchor view point or dives from there."""
        t_start = time.monotonic()
        rec.update({"frames": 0, "scores": {}, "shift": 0, "reason": "", "pitches_deg": [], "duration_s": 0.0})
        try:
            return await self._run(ctl, rp, what, rec, stay)
        finally:
            rec["duration_s"] = round(time.monotonic() - t_start, 2)
            ctl.pipeline.ids_provisional = False  # checked (or the check was skipped: nothing more to wait for)

    async def _run(self, ctl, rp, what: str, rec: dict, stay: bool) -> bool:
        from inspector.mission.reinspect_flight import CloseupFrames

        sh, pipe = ctl.sh, ctl.pipeline
        if ctl._fixed_mount:
            rec["reason"] = "no gimbal: the camera cannot tilt"
            ctl.event(f"{what}: skipped ({rec['reason']}); the row rests on GNSS", logging.WARNING)
            return True
        anchor = np.asarray(rp.anchor_view_m, float)

        def here() -> np.ndarray:  # the vehicle's position in the model frame with the current offset
            cam_v = ctl.cam_vehicle_now()
            return anchor if cam_v is None else np.asarray(cam_v, float) + ctl.offset_now()

        def hold_at(p: np.ndarray) -> np.ndarray:
            # the setpoint jumps to the hold point: rate-limited from the anchor view point, it first ran
            # towards the unchecked one (flight test: 3.2 m during a 1.9 s check)
            sh.target_model_m = p
            if stay and getattr(ctl, "_limiter", None) is not None:
                ctl._limiter.reset(p)
            return p

        hold = hold_at(here() if stay else anchor)
        a = r = None
        t0 = time.monotonic()
        while time.monotonic() - t0 < self.frame_a_s:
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
        chk = RowCheck(self.plant, pipe.cam, rp.row, min_gain=self.min_gain, max_miss_ratio=self.max_miss_ratio)
        hyps = chk.hypotheses(a.module_ids, a.image_px, a.world_m, r_tel_a) if r_tel_a is not None else []
        if len(hyps) < 2 or not any(h.shift == 0 for h in hyps):
            rec["reason"] = "no associated frame with a pose" if not hyps else "no neighbouring row labelling"
            ctl.event(f"{what}: skipped ({rec['reason']})", logging.WARNING if not hyps else logging.INFO)
            return True
        hook = pipe.frame_hook = CloseupFrames(pipe, ctl.offset_now())
        if stay:  # the offset is frozen from here on: this model point is a fixed GNSS point
            hold = hold_at(here())
        n, last = 0, -1
        sweeps = [self.tilts_deg]
        if self.widen_factor > 1.0:  # only flown when the first sweep leaves the labelling in doubt
            sweeps.append(tuple(t * self.widen_factor for t in self.tilts_deg))
        pitches: list[float] = []
        rec["pitches_deg"] = pitches  # filled as the sweeps are flown (an abort leaves those flown)
        try:
            for k_sweep, tilts in enumerate(sweeps):
                if k_sweep and not (n and chk.in_doubt(hyps)):
                    break
                if k_sweep:
                    ctl.event(f"{what}: scores {', '.join(f'{h.shift:+d}: {h.score:.2f}' for h in hyps)} leave the "
                              f"row in doubt: a wider tilt sweep", logging.INFO)
                sweep = [round(min(0.0, max(-90.0, rp.gimbal_pitch_deg + t)), 1) for t in tilts]
                pitches += sweep
                for pitch in sweep:
                    await set_attitude(ctl, rp.yaw_deg, pitch)
                    t0, n_here = time.monotonic(), 0
                    while time.monotonic() - t0 < self.tilt_s and n_here < self.frames:
                        if sh.abort is not None:
                            return False
                        sh.target_model_m = hold
                        await asyncio.sleep(0.05)
                        fr = hook.last
                        if fr is None or fr[0] == last:
                            continue
                        last = fr[0]
                        _, t_s, dets, tel = fr
                        if tel is None or not abs(tel.gimbal_pitch_deg - pitch) <= self.pitch_tol_deg:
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
            await set_attitude(ctl, rp.yaw_deg, rp.gimbal_pitch_deg)
            t0 = time.monotonic()
            while time.monotonic() - t0 < self.return_s:  # back at the pass pitch before the association restarts
                if sh.abort is not None:
                    return False
                await asyncio.sleep(0.05)
                fr = hook.last
                if fr is not None and fr[3] is not None and \
                        abs(fr[3].gimbal_pitch_deg - rp.gimbal_pitch_deg) <= self.pitch_tol_deg:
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
            if stay:  # the setpoint starts from where the vehicle is in the corrected frame and holds there
                hold = hold_at(here())
            need = float(np.linalg.norm(off)) + 1.5
            # checked frames decided the row (either labelling): its offset is the plant's, whatever
            # the budget said (the anchor may have been confirmed beyond it: `reach_m`)
            if n and need > ctl.p.max_offset_m:
                ctl.event(f"{what}: vision offset {np.round(off, 2).tolist()} m ({np.linalg.norm(off):.1f} m) is beyond "
                          f"the {ctl.p.max_offset_m:g} m GNSS + model budget; with the row checked, offsets up to "
                          f"{need:.1f} m are plausible from now on", logging.WARNING)
                ctl.p = replace(ctl.p, max_offset_m=need)
                pipe.max_offset_m = need
        # wait for the seeded association to give accepted poses again (bounded)
        t0, k, last = time.monotonic(), 0, -1
        while time.monotonic() - t0 < self.reseed_s and k < 2:
            if sh.abort is not None:
                return False
            sh.target_model_m = hold if stay else anchor  # stay: the caller moves on from here (settle or dive)
            await asyncio.sleep(0.05)
            rr = sh.last_result
            if rr is None or rr.frame == last:
                continue
            last = rr.frame
            k += int(rr.estimate.status == "pnp" and rr.plausible)
        if k < 2:
            ctl.event(f"{what}: the re-seeded association gave {k} accepted poses in {self.reseed_s:g} s",
                      logging.WARNING)
        return True

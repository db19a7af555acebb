"""Per-row closed-loop pieces of the mission: the per-frame vision pipeline, telemetry history,
anchor confirmation and the flight-quality metrics.

Everything here is synchronous; the controller runs `FramePipeline.process` in
`asyncio.to_thread` (one frame at a time, latest frame wins) and calls the rest from its loops.

    frame + telemetry at the frame time
      -> detector (unet | yolo | edge)            vision/
      -> Associator.update (structure, anchors, tracking, ids of the inspected row)
      -> Localizer.process (EPnP + filter)        estimation/
      -> patches of the associated modules (PatchStore, best N per module)
      -> camera = "both": their radiometric patches from the thermal frame of the same trigger
         (ThermalPatcher: model corners through the localized RGB pose and the rig)
      -> detections.jsonl / poses.csv lines (RunWriter) and the flight folder (FlightFolderWriter)
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from inspector.camera import CameraModel, camera_rotation_from_gimbal
from inspector.errors import ConfigError, InspectorError, WeightsError
from inspector.estimation.localizer import Localizer, LocalizerParams, PoseEstimate, TelemetrySample
from inspector.mission.planner import RowPlan, row_geometry
from inspector.plant import Plant
from inspector.types import Detections, Pose
from inspector.vision.anchors import detector_anchor_params
from inspector.vision.association import AssociationParams, Associator
from inspector.vision.patches import PatchParams, PatchStore, module_patch


# --------------------------------------------------------------------------- detector


def mission_unet_width(d, cam: CameraModel, plant: Plant, plan=None) -> int:
    """The U-Net input width of a mission: `detector.unet_input_width`, or for "auto" the widest of
    the rows' choices (`inspector.vision.unet.auto_unet_width`: the module short side seen from the
    middle of each planned pass; without a plan the default 480)."""
    from inspector.vision.unet import auto_unet_width, view_short_side_px

    w = d.unet_input_width
    if w != "auto":
        return int(w)
    if plan is None or not plan.rows:
        return 480
    widths = []
    for rp in plan.rows:
        mid_m = 0.5 * (np.asarray(rp.start_m, float) + np.asarray(rp.end_m, float))
        corners = plant.corners_m[plant.row_modules(rp.row)]
        widths.append(auto_unet_width(view_short_side_px(cam, mid_m, corners), (cam.width, cam.height)))
    return max(widths)


def build_detector(cfg, method: str, cam: CameraModel, plant: Plant, plan=None, camera: str = "rgb"):
    """The detector the mission flies with, or a WeightsError telling what to do instead.

    Parameters
    ----------
    cfg : MissionConfig ([detector] section)
    method : "unet", "yolo" or "edge" (overrides cfg.detector.method)
    cam : the camera model of the frames
    plant : the model plant (module size for the edge method)
    plan : the mission plan (the module size seen from its passes, for `unet_input_width = "auto"`)
    camera : the frames' camera, "rgb" or "thermal" (``mission.camera = "thermal"``: the thermal
        U-Net ``[models.unet_thermal]`` at its manifest content size, the edge method's
        "thermal" preset; YOLO has no thermal weights)
    """
    from inspector.vision.detector import make_detector

    d = cfg.detector
    if method == "edge":
        mods = plant.modules
        w = float(np.median([m.width_m for m in mods]))
        h = float(np.median([m.height_m for m in mods]))
        kw = {"preset": "thermal"} if camera == "thermal" else {}
        return make_detector("edge", camera=cam, max_dim_px=d.edge_max_dim_px, module_size_m=(w, h), **kw)
    manifest = Path(d.weights_dir) / "manifest.toml" if d.weights_dir else None
    if manifest is None:
        from inspector.weights import default_weights_dir

        manifest = default_weights_dir() / "manifest.toml"
    try:
        if method == "unet" and camera == "thermal":
            from inspector.vision.unet import manifest_unet_sizes

            sizes = manifest_unet_sizes(d.unet_input_width, "unet_thermal", manifest)
            logging.getLogger("inspector.mission").info("thermal U-Net input width %d px", sizes["content_size"][0])
            return make_detector("unet", manifest=manifest, model="unet_thermal", threshold=d.unet_threshold, **sizes)
        if method == "yolo" and camera == "thermal":
            raise WeightsError("no YOLO weights for thermal frames ship; fly mission.camera = 'thermal' with "
                               "--detector unet or edge")
        if method == "unet":
            from inspector.vision.unet import unet_sizes

            width = mission_unet_width(d, cam, plant, plan)
            logging.getLogger("inspector.mission").info("U-Net input width %d px (detector.unet_input_width = %r)", width, d.unet_input_width)
            return make_detector("unet", manifest=manifest, threshold=d.unet_threshold, **unet_sizes(width))
        if method == "yolo":
            return make_detector("yolo", manifest=manifest)
    except ConfigError:
        raise
    except InspectorError as e:
        raise WeightsError(f"detector {method!r} cannot start: {e}. Train/install the weights "
                           f"(inspector train, {manifest}) or fly with --detector edge") from None
    raise ConfigError(f"detector {method!r} is not one of unet, yolo, edge")


def mission_detector(cfg, requested: str | None, cam: CameraModel, plant: Plant,
                     plan=None, camera: str = "rgb") -> tuple[object, str, str]:
    """The mission's detector: `requested` (--detector) or the configured `detector.method`.

    A configured (not requested) learned detector whose weights are missing or unusable falls
    back to the edge method; the returned note says so (preflight log and events.log). An
    explicitly requested detector never falls back: its WeightsError is raised.

    Returns
    -------
    (detector, method actually used, note ("" when no fallback happened))
    """
    method = requested or cfg.detector.method
    try:
        return build_detector(cfg, method, cam, plant, plan, camera), method, ""
    except WeightsError as e:
        if requested or method == "edge":
            raise
        note = f"detector fallback: the configured detector {method!r} cannot start ({e}); flying with the edge method"
        return build_detector(cfg, "edge", cam, plant, camera=camera), "edge", note


# --------------------------------------------------------------------------- telemetry


class TelemetryHistory:
    """Recent telemetry samples (monotonic t_s) with interpolation to a frame time (thread-safe).

    Queries look only at the samples around their interval (bisection on the sample times): the
    dead reckoning asks for displacements on every processed frame, and copying a full history
    (3000 samples) per query cost ~4 ms each."""

    def __init__(self, maxlen: int = 3000) -> None:
        self._d: deque[TelemetrySample] = deque(maxlen=maxlen)
        self._t: deque[float] = deque(maxlen=maxlen)  # the samples' t_s, for bisection
        self._lock = threading.Lock()

    def add(self, s: TelemetrySample) -> None:
        with self._lock:
            if self._d and s.t_s <= self._d[-1].t_s:
                return
            self._d.append(s)
            self._t.append(float(s.t_s))

    def latest(self) -> TelemetrySample | None:
        with self._lock:
            return self._d[-1] if self._d else None

    def _window(self, t0_s: float, t1_s: float) -> tuple[list[TelemetrySample], bool]:
        """The samples from the last one at or before t0_s to the first one at or after t1_s (those
        inside included), and whether the history reaches back to t0_s (within 0.2 s)."""
        with self._lock:
            if not self._d:
                return [], False
            i0 = max(bisect.bisect_right(self._t, t0_s) - 1, 0)
            i1 = min(bisect.bisect_left(self._t, t1_s), len(self._d) - 1)
            covers = self._t[0] <= t0_s + 0.2
            return [self._d[i] for i in range(i0, i1 + 1)], covers

    def displacement_enu_m(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """Vehicle displacement (ENU) from t0_s to t1_s, the trapezoid integral of the telemetry
        velocity [m]; None when the history does not cover the interval or has no velocity."""
        if t1_s <= t0_s:
            return None
        d, covers = self._window(t0_s, t1_s)
        if not covers or len(d) < 1:
            return None
        ts = np.array([s.t_s for s in d])
        v = np.array([[s.ve_m_s, s.vn_m_s, -s.vd_m_s] for s in d], float)
        if not np.isfinite(v).all():
            return None
        if len(d) == 1:  # one sample for the whole interval (past the newest): its velocity
            return v[0] * (t1_s - t0_s)
        grid = np.concatenate([[t0_s], ts[(ts > t0_s) & (ts < t1_s)], [t1_s]])
        vg = np.stack([np.interp(grid, ts, v[:, i]) for i in range(3)], axis=1)
        return ((vg[1:] + vg[:-1]) * 0.5 * np.diff(grid)[:, None]).sum(axis=0)

    def gnss_displacement_enu_m(self, t0_s: float, t1_s: float, to_enu) -> np.ndarray | None:
        """Vehicle displacement (ENU) from t0_s to t1_s from the reported positions [m]: the positions
        interpolated at both times (`to_enu(lon_deg, lat_deg, alt_m)` -> plant-frame metres), past the
        newest sample continued with its velocity; None when the history does not cover t0_s."""
        if t1_s <= t0_s:
            return None
        with self._lock:
            if len(self._d) < 2 or self._t[0] > t0_s + 0.2:
                return None
            t_newest = self._t[-1]
        a = self.at(t0_s)
        t_end = min(t1_s, t_newest)
        b = self.at(max(t_end, t0_s))
        if a is None or b is None or not np.isfinite([a.lat_deg, a.lon_deg, a.alt_m, b.lat_deg, b.lon_deg,
                                                       b.alt_m]).all():
            return None
        out = (np.asarray(to_enu(b.lon_deg, b.lat_deg, b.alt_m), float).reshape(3)
               - np.asarray(to_enu(a.lon_deg, a.lat_deg, a.alt_m), float).reshape(3))
        if t1_s > t_end:
            rest = self.displacement_enu_m(max(t_end, t0_s), t1_s)
            if rest is None:
                return None
            out = out + rest
        return out

    def at(self, t_s: float) -> TelemetrySample | None:
        """Linear interpolation (angles through the wrap) at t_s; the newest sample when t_s is newer."""
        with self._lock:
            if not self._d:
                return None
            if t_s >= self._t[-1]:
                return self._d[-1]
            if t_s <= self._t[0]:
                return self._d[0]
            k = bisect.bisect_left(self._t, t_s)
            a, b = self._d[k - 1], self._d[k]
        f = (t_s - a.t_s) / max(b.t_s - a.t_s, 1e-9)
        vals = {}
        for name in TelemetrySample.__dataclass_fields__:
            if name == "t_s":
                continue
            va, vb = getattr(a, name), getattr(b, name)
            if name.endswith("_deg") and ("yaw" in name or "roll" in name or "pitch" in name) and not name.startswith("l"):
                dv = (vb - va + 180.0) % 360.0 - 180.0
                vals[name] = va + f * dv
            else:
                vals[name] = va + f * (vb - va)
        return TelemetrySample(t_s=t_s, **vals)


# --------------------------------------------------------------------------- per-frame pipeline


@dataclass(frozen=True, slots=True)
class FrameResult:
    """What one processed frame produced (handed to the guidance and the dashboard)."""

    frame: int
    t_s: float
    estimate: PoseEstimate
    n_detections: int
    n_associated: int
    bench_end: bool
    association_status: str
    patches_written: int
    cam_vehicle_m: np.ndarray | None  # GNSS camera position in the model frame at the frame time
    detector_ms: float
    total_ms: float
    plausible: bool = False  # set by the controller: the implied vision offset is within its bound
    note: str = ""  # a pipeline event worth logging (re-anchoring), "" otherwise
    thermal_written: int = 0  # radiometric patches that became their module's best in this frame
    gaps: tuple = ()  # (bench_a, bench_b) of the labelled bench gaps the association reported in view


class FramePipeline:
    """Detector -> association -> localizer -> patches for the row being flown.

    Parameters
    ----------
    plant : the model plant (the app's plant.geojson)
    cam : camera model
    detector : object with `detect(image) -> Detections`
    localizer_params : LocalizerParams
    patch_store : PatchStore (None: no patches)
    run : RunWriter for detections.jsonl / poses.csv (None: not written)
    flight : FlightFolderWriter of the run's own flight folder (None: not written)
    thermal : `inspector.vision.thermal_patches.ThermalPatcher` (camera = "both"): every module with a
        valid RGB patch in a frame that carries a thermal frame (`Frame.thermal_dn`) also gets its
        radiometric patch offered; None: RGB only
    camera_mount : rotation from the gimbal camera's axes to `cam`'s (`Localizer(camera_mount=...)`;
        the thermal camera of a thermal-only mission), None = `cam` is the gimbal's camera
    """

    def __init__(self, plant: Plant, cam: CameraModel, detector, localizer_params: LocalizerParams,
                 patch_store: PatchStore | None = None, run=None, flight=None,
                 patch_params: PatchParams = PatchParams(), thermal=None, camera_mount=None) -> None:
        self.plant, self.cam, self.detector = plant, cam, detector
        self.camera_mount = camera_mount
        self.thermal = thermal
        self.thermal_sync_tol_s = 0.005  # thermal and RGB triggers closer than this share the pose [s]
        self.localizer_params = localizer_params
        self.patch_store, self.run, self.flight = patch_store, run, flight
        self.patch_params = patch_params
        self.row: int | None = None
        self.associator: Associator | None = None
        self.localizer: Localizer | None = None
        self.last_association = None
        self.n_frames = 0
        self.inspect_ids: set[str] = set()
        self.max_offset_m = float("inf")  # patches only when the pose agrees with GNSS within this [m]
        self.gnss_jump_m = np.zeros(3)  # GNSS position jumps the controller detected (ENU) [m]
        self.anchor_params = detector_anchor_params(getattr(detector, "name", ""))
        self.reanchor_rejected_n = 4  # this many rejected PnP poses in a row drop the tracks [-]
        self._n_rejected = 0
        # frame gaps longer than reanchor_gap_factor x the typical frame interval (or reanchor_gap_s)
        # may reset the tracks: a 1.0 s application stall at 3 fps moved the camera 0.83 columns and
        # the tracks carried every id one column on, while the absolute 1 s bound let it pass
        self.reanchor_gap_s = 1.0  # [s]
        self.reanchor_gap_factor = 1.8  # [-]
        self._frame_dt_s: float | None = None  # typical frame interval (running median of recent ones) [s]
        self._recent_dt_s: list[float] = []
        self.reanchor_move_cols = 0.35  # ... when the camera moved more than this many columns [-]
        # after the tracks were dropped (anchor confirmed), the ids come from the dead-reckoned pose only
        # while that is within a fraction of a column; when no seed is taken for this long, the fresh
        # associator may also initialise at the next bench gap or end in view, as at a row start (the
        # pose only picks which gap). Measured: a PPA2 flight under CPU load lost vision at 4 fps, the
        # predicted pose stayed 0.2-0.5 columns off and no seed was taken for 5 minutes
        self.reacquire_s = 2.0  # [s]
        self.reacquire_max_cols = 1.0  # ... and must agree with the predicted pose within this [columns]
        self.n_reacquire_rejected = 0
        self._reacquire_note = ""
        self._unseeded_since_s: float | None = None
        self._seeded_t_s: float | None = None  # frame time of the last seed from a predicted pose
        self.tel_history: TelemetryHistory | None = None  # positions and velocities for dead reckoning over gaps
        # dead reckoning over frame gaps: the telemetry velocity integral, or the reported positions'
        # difference where those followed the vision poses of the last seconds better
        # (`dead_reckoning_source`). Measured on PX4 SITL SIH under CPU load (2 cores, another test
        # worker running): its velocity integral over-stated the motion of its own reported position (from
        # which the sim camera renders) by 25-75 % (5.58 m against 4.45 m over 8 s) and seeded the ids
        # one column ahead after 0.7 s gaps (ids 71 %); its positions matched the camera's motion to 9 mm
        # (p90, 115 gaps). In the embedded simulator the velocity is exact and the GNSS error wanders
        # (0.66 m in 6 s after a 5 m jump): the velocity there.
        self.dr_baseline_s = 2.0  # vision pairs this far apart check the two sources [s]
        self.dr_jump_m = 0.5  # positions further than this + dr_velocity_tol x |velocity integral| from it:
        self.dr_velocity_tol = 0.5  # ... a GNSS jump inside the gap, the velocity integral then [m], [-]
        self._vision_track: deque[tuple[float, np.ndarray]] = deque(maxlen=60)  # accepted PnP (t_s, position)
        self._dr_source: tuple[float, str] | None = None  # (newest vision t_s it was decided on, source)
        # an accepted PnP pose this many columns from the dead-reckoned one (last accepted PnP + the
        # telemetry displacement, at most dr_baseline_s old) means the ids were carried to the
        # neighbouring columns while the filter followed them. Measured: an 8 m/s gust in a fault
        # flight under CPU load (2 fps, 0.33-1 s frame intervals) shifted every id one column per
        # frame for three frames, the filtered pose went 3 m along the row and 16 of 30 patches showed
        # the neighbouring module; every PnP pose was accepted
        # the dead reckoning's own error grows with its displacement (PX4 SITL under load overstated
        # its velocity 25-75 %, see above): the bound widens by id_jump_dr_frac of it
        self.id_jump_cols = 0.6  # [-]
        self.id_jump_dr_frac = 0.2  # [-]
        self.n_id_jumps = 0
        self.n_reanchors = 0
        self.n_reacquires = 0  # fresh associators allowed to initialise at gaps/ends after the anchor
        # the row's ids are not verified yet (a row check follows the anchor): detections.jsonl marks the
        # frame "ids_provisional" and the sim's truth check scores those ids apart. The anchor labels a
        # row by GNSS + model; with their error over half the row pitch it labels the neighbouring row
        self.ids_provisional = False
        self._assoc_params: AssociationParams | None = None
        self._anchored = False  # the association had ids in this row (an anchor was seen)
        self.anchor_confirmed = False  # the controller confirmed the row's anchor (`confirm_anchor`)
        # (t_s, PnP pose) of the last accepted PnP frame (the row check sets its own)
        self._ref: tuple[float, Pose] | None = None
        self._last_t_s: float | None = None
        # optional replacement of `process` (frame, tel, save_patches) -> FrameResult; the re-inspection
        # close-ups install one (inspector.mission.reinspect_flight.CloseupFrames), None: the normal chain
        self.frame_hook = None

    def start_row(self, rp: RowPlan, init: str = "any") -> None:
        """New associator and filter for the row (the association is per row)."""
        self.row = rp.row
        self._assoc_params = AssociationParams(direction=rp.direction, init=init)
        self.associator = self._new_associator(self._assoc_params)
        self._anchored = False
        self.anchor_confirmed = False
        self._last_t_s = None
        self._ref = None
        self._vision_track.clear()
        self._dr_source = None
        self._n_rejected = 0
        self._unseeded_since_s = None
        self.ids_provisional = False
        self._recent_dt_s = []
        self._frame_dt_s = None
        self._col_m = float(np.median([self.plant.modules[i].width_m for i in self.plant.row_modules(rp.row)]))
        self._row_z_m = float(np.mean(self.plant.corners_m[list(self.plant.row_modules(rp.row))][:, :, 2]))

        def assoc(frame, t_s, dets, image, pred):
            was = self.associator.initialised
            a = self.associator.update(frame, t_s, dets, image, pred)
            if not was and self.associator.initialised and self._unseeded_since_s is not None \
                    and self.associator.p.init != "none":
                a = self._check_reacquired(frame, t_s, dets, image, pred, a)
            self.last_association = a
            return a

        self.localizer = Localizer(self.plant, self.cam, self.localizer_params, associator=assoc,
                                   camera_mount=self.camera_mount)
        self.inspect_ids = {self.plant.ids[i] for i in self.plant.row_modules(rp.row)}

    def confirm_anchor(self) -> None:
        """The controller confirmed the row's anchor: from now on dropped tracks are re-seeded only
        from the dead-reckoned pose (`_drop_tracks`)."""
        self.anchor_confirmed = True

    def _drop_tracks(self) -> None:
        """A fresh associator. After the anchor is confirmed it is seeded only from the dead-reckoned
        pose (`seed_association_from_pose`, in `process`) and must not initialise itself: at gaps the
        associator's gap initialisation gave one line ids two columns off on rendered PPA1 frames,
        and a bench end a few metres into the row (the end column cut by a missed detection on both
        lines) gave every id one column off in a fault flight, while the dead-reckoned pose is good
        to a fraction of a column after a few seconds without frames. Before that (a frame gap while
        the anchor is being confirmed) it initialises as the row did: the bench end is in view, and a
        seed-only associator would leave the confirmation waiting for the bounded search (12 s in a
        PX4 flight under load)."""
        init = "none" if self.anchor_confirmed else self._assoc_params.init
        self.associator = self._new_associator(dataclasses.replace(self._assoc_params, init=init))
        self._n_rejected = 0

    def _check_reacquired(self, frame, t_s, dets, image, pred, a):
        """A re-acquisition at a gap or end must agree with the predicted pose (dead-reckoned from the
        last accepted vision pose, else the filter's prediction) within `reacquire_max_cols` columns;
        else it is dropped before PnP and the frame stays without ids. Measured: on a loaded PPA2
        flight false gaps (missed detections) initialised ids 2-17 columns off, 4553 wrong ids."""
        pose = self._dead_reckoned(t_s) or pred
        off = pose_column_offset(self.associator, a, pose) if pose is not None else None
        if off is not None and abs(off) <= self.reacquire_max_cols:
            return a
        self.n_reacquire_rejected += 1
        self._reacquire_note = ("re-acquisition at a gap/end ignored: "
                                + ("no predicted pose to check it" if pose is None else
                                   "too few modules to check it" if off is None else
                                   f"{off:+.1f} columns from the predicted pose"))
        self.associator = self._new_associator(dataclasses.replace(self._assoc_params, init="none"))
        return self.associator.update(frame, t_s, dets, image, pred)

    def _repair_id_jump(self, t_s: float, association, est: PoseEstimate) -> tuple[PoseEstimate, str]:
        """Check an accepted PnP pose against the dead-reckoned one; where it is more than
        `id_jump_cols` columns (+ `id_jump_dr_frac` of the dead-reckoned displacement) off along the
        ground and most tracked ids differ from the ones the dead-reckoned pose gives (which needs
        that pose to project within 0.3 columns of the detections: `pose_assignment`), those ids
        replace them, the filter restarts at the dead-reckoned pose and this frame's estimate is
        returned as rejected (no offset update, no patches).
        Returns (estimate, note)."""
        if (est.status != "pnp" or est.pose_pnp is None or not self.anchor_confirmed or self._ref is None
                or t_s - self._ref[0] > self.dr_baseline_s):
            return est, ""
        dr = self._dead_reckoned(t_s)
        if dr is None:
            return est, ""
        # compared where the optical axes meet the row's height: a PnP pose on shifted ids splits the
        # shift between its position and its attitude (at 16 m, a 1 m column is 3.6 deg), the point
        # it looks at moves by the whole column
        aim_off = aim_point_m(est.pose_pnp, self._row_z_m) - aim_point_m(dr, self._row_z_m)
        off_m = float(np.linalg.norm(aim_off[:2]))
        moved_m = float(np.linalg.norm((dr.position_m - self._ref[1].position_m)[:2]))
        if off_m <= self.id_jump_cols * self._col_m + self.id_jump_dr_frac * moved_m:
            return est, ""
        assign = pose_assignment(self.associator, association, dr)
        common, wrong = id_disagreement(self.associator.track_k, assign)
        if not common or wrong <= 0.5 * common:
            return est, ""
        self.associator.track_k = dict(assign)
        self.localizer.reseed(t_s, dr)
        self.n_id_jumps += 1
        self.n_reanchors += 1
        note = (f"PnP pose {off_m:.2f} m from the dead-reckoned one ({self.dead_reckoning_source()} displacement "
                f"since the last accepted pose) and {wrong}/{common} ids disagree with it: ids replaced "
                f"({len(assign)} modules), filter restarted there")
        return dataclasses.replace(est, pose=dr, status="rejected", reason="ids jumped"), note

    def _dead_reckoned(self, t_s: float, r_world_from_cam: np.ndarray | None = None) -> Pose | None:
        """The last accepted vision pose moved by the telemetry displacement since (`moved_since`),
        with `r_world_from_cam`, else its own attitude turned by the telemetry camera rotation since
        (`rotated_since`); None without a displacement."""
        if self._ref is None:
            return None
        d = self.moved_since(self._ref[0], t_s)
        if d is None:
            return None
        r = self.rotated_since(self._ref[0], t_s, self._ref[1].r_world_from_cam) if r_world_from_cam is None \
            else r_world_from_cam
        return Pose(r, self._ref[1].position_m + d)

    def rotated_since(self, t0_s: float, t1_s: float, r0_world_from_cam: np.ndarray) -> np.ndarray:
        """The camera attitude at t1 from the one at t0 and the telemetry (gimbal) rotations at both:
        R1 = R_tel(t1) R_tel(t0)^T R0, i.e. the vision attitude keeps its offset from the telemetry's
        in the camera frame (a mounting error) and follows the gimbal and yaw moves. R0 itself when
        the telemetry has no camera attitude. (The row check seeds right after its gimbal sweep: the
        attitude of its frame A no longer held.)"""
        r0 = np.asarray(r0_world_from_cam, float)
        if self.tel_history is None or self.localizer is None:
            return r0
        a, b = self.tel_history.at(t0_s), self.tel_history.at(t1_s)
        if a is None or b is None:
            return r0
        ra, rb = self.localizer.telemetry_to_model(a)[2], self.localizer.telemetry_to_model(b)[2]
        if ra is None or rb is None:
            return r0
        return rb @ ra.T @ r0

    def _reacquire_at_anchors(self, t_s: float, note: str) -> str:
        """After the anchor: when the association has had no ids for `reacquire_s`, let a fresh
        associator initialise at a bench gap or end as well (the seeds from the predicted pose stay
        possible); returns the frame's note."""
        if self._reacquire_note:
            note = ((note + "; ") if note else "") + self._reacquire_note
            self._reacquire_note = ""
        if not self.anchor_confirmed or self.associator.initialised:
            if self._unseeded_since_s is not None and self.associator.initialised and \
                    t_s - self._unseeded_since_s > self.reacquire_s:
                how = "the predicted pose" if self._seeded_t_s == t_s else "a bench gap or end"
                note = ((note + "; ") if note else "") + (
                    f"ids again after {t_s - self._unseeded_since_s:.1f} s without (from {how})")
            self._unseeded_since_s = None
            return note
        if self._unseeded_since_s is None:
            self._unseeded_since_s = t_s
            return note
        if self.associator.p.init == "none" and t_s - self._unseeded_since_s > self.reacquire_s:
            self.associator = self._new_associator(dataclasses.replace(self._assoc_params, init="any"))
            self.n_reacquires += 1
            note = ((note + "; ") if note else "") + (
                f"no ids for {t_s - self._unseeded_since_s:.1f} s: the association may re-initialise at the next "
                f"bench gap or end in view")
        return note

    def _new_associator(self, params: AssociationParams) -> Associator:
        return Associator(self.plant, self.cam, self.row, params, anchor_params=self.anchor_params)

    def long_gap_s(self) -> float:
        """Frame gaps longer than this may drop the tracks [s]: `reanchor_gap_factor` x the typical
        frame interval, at most `reanchor_gap_s` (that bound alone before the interval is known)."""
        if self._frame_dt_s is None:
            return self.reanchor_gap_s
        return min(self.reanchor_gap_s, self.reanchor_gap_factor * self._frame_dt_s)

    def _note_frame_interval(self, dt_s: float) -> None:
        """Keep the typical frame interval: the median of the last 15 (a stall is one outlier)."""
        self._recent_dt_s.append(dt_s)
        del self._recent_dt_s[:-15]
        if len(self._recent_dt_s) >= 3:
            self._frame_dt_s = float(np.median(self._recent_dt_s))

    def moved_since(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """ENU displacement of the vehicle from t0 to t1 [m]: the telemetry velocity integral, or the
        reported positions where `dead_reckoning_source` found them closer to the vision motion
        (`dead_reckoning_displacement` keeps the velocity across a GNSS jump)."""
        if self.tel_history is None:
            return None
        d_vel = self.tel_history.displacement_enu_m(t0_s, t1_s)
        if d_vel is None:
            return None
        source = self.dead_reckoning_source()
        if source == "velocity":
            return d_vel
        d_pos = self.tel_history.gnss_displacement_enu_m(t0_s, t1_s, self.plant.frame.to_enu)
        d, _ = dead_reckoning_displacement(d_pos, d_vel, self.dr_jump_m, self.dr_velocity_tol)
        return d

    def dead_reckoning_source(self) -> str:
        """"velocity" or "gnss": which telemetry displacement followed the accepted vision poses of
        this row better over `dr_baseline_s` (decided again when a vision pose was added)."""
        if not self._vision_track or self.tel_history is None:
            return "velocity"
        newest = self._vision_track[-1][0]
        if self._dr_source is not None and self._dr_source[0] == newest:
            return self._dr_source[1]
        track = list(self._vision_track)
        times = np.array([t for t, _ in track])
        vis, vel, pos = [], [], []
        for i in range(len(track) - 1, 0, -1):  # the newest pairs first, at most 6
            k = int(np.searchsorted(times, times[i] - self.dr_baseline_s, side="right")) - 1
            if k < 0:
                break
            if times[i] - times[k] > 2.0 * self.dr_baseline_s:
                continue
            dv = self.tel_history.displacement_enu_m(times[k], times[i])
            dp = self.tel_history.gnss_displacement_enu_m(times[k], times[i], self.plant.frame.to_enu)
            if dv is None or dp is None:
                continue
            vis.append(track[i][1] - track[k][1])
            vel.append(dv)
            pos.append(dp)
            if len(vis) >= 6:
                break
        source = dead_reckoning_source(np.array(vis).reshape(-1, 3), np.array(vel).reshape(-1, 3),
                                       np.array(pos).reshape(-1, 3))
        self._dr_source = (newest, source)
        return source

    def thermal_pose(self, pose: Pose, frame) -> Pose | None:
        """The RGB pose at the thermal frame's trigger (``thermal_t_s - rig.time_offset_s``): the frame's
        pose, moved by the telemetry displacement when the triggers differ; None when that is unknown."""
        t_th = getattr(frame, "thermal_t_s", math.nan)
        if not math.isfinite(t_th):
            return pose
        dt = t_th - self.thermal.rig.time_offset_s - frame.t_s
        if abs(dt) <= self.thermal_sync_tol_s:
            return pose
        # tens of ms between the triggers: the velocity integral (no source decision on every frame:
        # `dead_reckoning_source` costs ~20 ms when a vision pose was added)
        d = self.tel_history.displacement_enu_m(min(frame.t_s, frame.t_s + dt), max(frame.t_s, frame.t_s + dt)) \
            if self.tel_history is not None else None
        if d is None:
            return None
        return Pose(pose.r_world_from_cam, pose.position_m + (d if dt > 0 else -d))

    def record_flight_frame(self, frame) -> None:
        """The frame into the run's own flight folder (replayable), with the simulator's truth of it
        when it has one; nothing without a flight folder."""
        if self.flight is None:
            return
        self.flight.add_frame(frame.index, frame.t_s, frame.image)
        tr = frame.truth
        if tr is not None:
            self.flight.add_truth_pose(frame.index, frame.t_s, tr.pose_model)
            self.flight.add_visible(frame.index, tr.visible_ids, tr.visible_corners_px)
            self.flight.add_gaps(frame.index, tr.gaps)

    def process(self, frame, tel: TelemetrySample | None, save_patches: bool) -> FrameResult:
        """Run the whole per-frame chain on one Frame (inspector.frames.Frame)."""
        if self.frame_hook is not None:
            return self.frame_hook(frame, tel, save_patches)
        t0 = time.perf_counter()
        img = frame.image
        dets: Detections = self.detector.detect(img)
        t1 = time.perf_counter()
        self.last_association = None
        if self.localizer is None:
            raise InspectorError("FramePipeline.process before start_row")
        note = ""
        gap_s = frame.t_s - self._last_t_s if self._last_t_s is not None else 0.0
        self._last_t_s = frame.t_s
        long_gap = gap_s > self.long_gap_s()
        if gap_s > 0.0:
            self._note_frame_interval(gap_s)
        if self._anchored and self.associator.initialised and long_gap:
            moved = self.moved_since(frame.t_s - gap_s, frame.t_s)
            if moved is None or float(np.linalg.norm(moved[:2])) > self.reanchor_move_cols * self._col_m:
                # the LK tracks cannot bridge this (on the periodic rows they would carry the ids to the
                # neighbouring columns): drop them and re-anchor below
                self._drop_tracks()
                note = (f"no frame for {gap_s:.1f} s (camera moved "
                        f"{'?' if moved is None else f'{np.linalg.norm(moved[:2]):.2f}'} m): tracks dropped")
        est = self.localizer.process(frame.index, frame.t_s, dets, tel, img)
        a = self.last_association
        if a is not None and self.associator.initialised:
            est, jump_note = self._repair_id_jump(frame.t_s, a, est)
            if jump_note:
                note = (note + "; " if note else "") + jump_note
        self._n_rejected = self._n_rejected + 1 if est.status == "rejected" else 0
        if a is not None and self.associator.initialised:
            self._anchored = True
            if est.status == "pnp" and est.pose is not None:
                # the accepted PnP pose itself (it fits this frame's detections), with its own rotation in
                # the seeds: the filtered pose follows the telemetry velocity, 0.2-0.3 m off along the row
                # when that overstates the motion (PX4 SITL under load, see dr_baseline_s)
                self._ref = (frame.t_s, est.pose if est.pose_pnp is None else est.pose_pnp)
                self._vision_track.append((frame.t_s, np.asarray(self._ref[1].position_m, float)))
            if self._n_rejected >= self.reanchor_rejected_n and self._ref is not None:
                # the filter keeps rejecting what the association gives: check its ids against the
                # dead-reckoned pose and replace them where they disagree
                pose = self._dead_reckoned(frame.t_s, est.pose.r_world_from_cam if est.pose is not None else None)
                if pose is not None:
                    assign = pose_assignment(self.associator, a, pose)
                    common, wrong = id_disagreement(self.associator.track_k, assign)
                    if common and wrong > 0.5 * common:
                        self.associator.track_k = dict(assign)
                        self.n_reanchors += 1
                        note = (f"{self._n_rejected} PnP poses in a row rejected and {wrong}/{common} ids "
                                f"disagree with the dead-reckoned pose: ids replaced ({len(assign)} modules)")
                    self._n_rejected = 0
        elif a is not None and self._anchored and self.anchor_confirmed and est.pose is not None:
            # tracking lost after the anchor: ids from the model projected with the pose dead-reckoned
            # from the last accepted vision pose (`_dead_reckoned`: moved_since, rotated_since)
            dr = self._dead_reckoned(frame.t_s)
            pose, how = (dr, "dead-reckoned") if dr is not None else (est.pose, "filter")
            src = f", {self.dead_reckoning_source()} displacement" if dr is not None else ""
            n = seed_association_from_pose(self.associator, a, pose)
            if n:
                self._seeded_t_s = frame.t_s
                self.n_reanchors += 1
                note = (note + "; " if note else "") + f"association re-anchored from the {how} pose ({n} modules{src})"
        note = self._reacquire_at_anchors(frame.t_s, note)
        cam_vehicle = None
        if tel is not None:
            pos, _, _ = self.localizer.telemetry_to_model(tel)
            cam_vehicle = pos
        n_assoc = 0
        written = 0
        thermal_written = 0
        ids: list[str | None] = [None] * len(dets.modules)
        tracks: list[int | None] = [None] * len(dets.modules)
        gaps: list[dict] = []
        bench_end = False
        mods = dets.modules
        if a is not None:
            # detections.jsonl lists the association's filtered detections with ids
            mods = tuple(x.detection for x in a.detections)
            ids = [x.module_id for x in a.detections]
            tracks = [x.track_id for x in a.detections]
            n_assoc = sum(1 for m in ids if m)
            gaps = [{"u_px": round(g.u_px, 2), "v_px": round(g.v_px, 2), "row": g.row, "bench_a": g.bench_a,
                     "bench_b": g.bench_b} for g in a.anchors.gaps]
            bench_end = bool(a.anchors.bench_end)
            pose = est.pose
            plausible = pose is not None and (cam_vehicle is None or
                                              offset_plausible(pose.position_m - cam_vehicle, self.gnss_jump_m,
                                                               self.max_offset_m))
            if save_patches and self.patch_store is not None and plausible and est.status in ("pnp", "predicted"):
                thermal_dn = getattr(frame, "thermal_dn", None) if self.thermal is not None else None
                pose_th = self.thermal_pose(pose, frame) if thermal_dn is not None else None
                for x in a.detections:
                    if not x.module_id or x.module_id not in self.inspect_ids:
                        continue
                    mi = self.plant.index(x.module_id)
                    m = self.plant.modules[mi]
                    corners = np.asarray(x.detection.corners_px, float) if x.detection.logical_rc is not None else None
                    patch, q, _ = module_patch(img, self.cam, pose, self.plant.corners_m[mi], m.width_m, m.height_m,
                                               self.patch_params, detected_center_px=x.detection.center_px,
                                               detected_corners_px=corners)
                    if self.patch_store.offer(x.module_id, frame.index, frame.t_s, pose, patch, q):
                        written += 1
                    if pose_th is not None and patch is not None and q.valid:
                        thermal_written += self.thermal.offer(thermal_dn, frame.index, frame.thermal_t_s, pose_th,
                                                              x.module_id, m.row, self.plant.corners_m[mi], m.width_m,
                                                              m.height_m, x.detection.center_px)
        fd = Detections(tuple(mods), dets.timings_ms, dets.method)
        if self.run is not None:
            self.run.detections(frame.index, frame.t_s, fd, ids, tracks, gaps, bench_end,
                                extra={"status": est.status, "reason": est.reason,
                                       "association": a.status if a is not None else "none",
                                       **({"ids_provisional": True} if self.ids_provisional else {})})
            if est.pose is not None:
                self.run.pose(frame.index, frame.t_s, est.pose, "kalman", est.eps_r_px, est.n_points)
            if est.pose_pnp is not None:
                self.run.pose(frame.index, frame.t_s, est.pose_pnp, "pnp", est.eps_r_px, est.n_points)
        self.record_flight_frame(frame)
        self.n_frames += 1
        t2 = time.perf_counter()
        return FrameResult(frame.index, frame.t_s, est, len(dets.modules), n_assoc, bench_end,
                           a.status if a is not None else "none", written, cam_vehicle,
                           (t1 - t0) * 1e3, (t2 - t0) * 1e3, note=note, thermal_written=thermal_written,
                           gaps=tuple((g.bench_a, g.bench_b) for g in a.anchors.gaps) if a is not None else ())


def dead_reckoning_source(vision_m: np.ndarray, velocity_m: np.ndarray, gnss_m: np.ndarray,
                          min_pairs: int = 3, min_velocity_error_m: float = 0.15, ratio: float = 0.5) -> str:
    """Which telemetry displacement to dead-reckon with, judged on pairs of accepted vision poses:
    "gnss" (the reported positions' difference) only when its median distance to the vision
    displacement is below `ratio` x that of the velocity integral and the velocity's is above
    `min_velocity_error_m`; else "velocity" (also with fewer than `min_pairs` pairs).

    On a real vehicle and in the embedded simulator the velocity is the better one over seconds (the
    GNSS error wanders, and jumps); a PX4 SITL starved of CPU reports velocities that its positions,
    and the camera rendered from them, do not follow.

    Parameters
    ----------
    vision_m, velocity_m, gnss_m : (n, 3) displacements over the same n time pairs [m]
    """
    vision_m, velocity_m, gnss_m = (np.asarray(a, float).reshape(-1, 3) for a in (vision_m, velocity_m, gnss_m))
    if not len(vision_m) == len(velocity_m) == len(gnss_m):
        raise ValueError(f"dead_reckoning_source: {len(vision_m)}, {len(velocity_m)}, {len(gnss_m)} pairs differ")
    if len(vision_m) < min_pairs:
        return "velocity"
    e_vel = float(np.median(np.linalg.norm(velocity_m - vision_m, axis=1)))
    e_pos = float(np.median(np.linalg.norm(gnss_m - vision_m, axis=1)))
    return "gnss" if e_vel > min_velocity_error_m and e_pos < ratio * e_vel else "velocity"


def dead_reckoning_displacement(d_gnss_m: np.ndarray | None, d_velocity_m: np.ndarray, jump_m: float = 0.5,
                                velocity_tol: float = 0.5) -> tuple[np.ndarray, str]:
    """The displacement over a gap where `dead_reckoning_source` chose the positions: their
    difference, unless it disagrees with the velocity integral by more than ``jump_m + velocity_tol
    * |d_velocity_m|`` (a GNSS jump or reset inside the gap: the velocity integral then). The bound is
    relative so that the velocity scale error which made the positions the choice keeps them.

    Parameters
    ----------
    d_gnss_m : (3,) displacement from the reported positions [m], or None (not available)
    d_velocity_m : (3,) displacement integrated from the reported velocity [m]
    jump_m : absolute part of the disagreement bound [m]
    velocity_tol : relative part of the bound, a fraction of ``|d_velocity_m|`` [-]

    Returns
    -------
    (displacement [m], "gnss" | "velocity")
    """
    d_vel = np.asarray(d_velocity_m, float).reshape(3)
    if d_gnss_m is None:
        return d_vel, "velocity"
    d_pos = np.asarray(d_gnss_m, float).reshape(3)
    if not np.isfinite(d_pos).all():
        return d_vel, "velocity"
    if float(np.linalg.norm(d_pos - d_vel)) > jump_m + velocity_tol * float(np.linalg.norm(d_vel)):
        return d_vel, "velocity"
    return d_pos, "gnss"


def offset_plausible(offset_m: np.ndarray, gnss_jump_m: np.ndarray, max_offset_m: float) -> bool:
    """Is a vision pose plausible against GNSS: the implied model-vs-GNSS offset (vision position
    minus GNSS camera position, ENU) within `max_offset_m`, either as measured or after allowing for
    the GNSS jump the controller detected (a jump moves the measured offset by minus the jump).

    Either suffices: on PX4 SITL a hard transit acceleration made the jump detector report a few
    metres (position and velocity streams of different latency), and adding that alone to a 2.2 m
    offset rejected every pose of the anchor phase.

    Parameters
    ----------
    offset_m : (3,) vision minus GNSS camera position [m]
    gnss_jump_m : (3,) GNSS jump not yet absorbed (`MissionController._gnss_jump_check`) [m]
    max_offset_m : the bound [m]
    """
    off = np.asarray(offset_m, float)
    return bool(min(np.linalg.norm(off), np.linalg.norm(off + np.asarray(gnss_jump_m, float))) <= max_offset_m)


def seed_association_from_pose(associator: Associator, association, pose: Pose, max_frac: float = 0.3,
                               min_modules: int = 4) -> int:
    """Re-anchor an uninitialised associator: ids of this frame's tracks from the model projected
    with a predicted pose (`pose_assignment`). The tracks then carry the ids from the next frame
    on (the associator's own propagation and gap re-checks apply).

    Returns
    -------
    int : the number of tracks seeded (0: not re-anchored)
    """
    if associator.initialised:
        return 0
    assign = pose_assignment(associator, association, pose, max_frac, min_modules)
    if not assign:
        return 0
    associator.track_k.update(assign)
    associator.initialised = True
    return len(assign)


def _projected_row(associator: Associator, pose: Pose):
    """(cells (line, column, module index), their image centres (N, 2), in front of the camera
    (N,), projected column spacing [px]) of the associator's row seen from `pose`; None when fewer
    than two neighbouring columns are in front of it."""
    from inspector.camera import project_points

    ch = associator.chain
    cells = [(l, k, ch.module_index(l, k)) for l in range(ch.n_lines) for k in range(len(ch))
             if ch.module_index(l, k) >= 0]
    if not cells:
        return None
    uv, depth = project_points(associator.cam, pose, associator.plant.centers_m[[c[2] for c in cells]])
    ok = depth > 0
    # projected column spacing [px] (median over neighbouring columns in view)
    steps = [float(np.linalg.norm(uv[i] - uv[i + 1])) for i in range(len(cells) - 1)
             if ok[i] and ok[i + 1] and cells[i][0] == cells[i + 1][0] and cells[i + 1][1] == cells[i][1] + 1]
    if ok.sum() < 2 or not steps:
        return None
    return cells, uv, ok, float(np.median(steps))


def id_disagreement(track_k: dict, assign: dict) -> tuple[int, int]:
    """(tracks in both, tracks whose id differs) between the associator's track -> id map and an
    assignment from a pose (`pose_assignment`)."""
    common = [t for t in assign if t in track_k]
    return len(common), sum(1 for t in common if track_k[t] != assign[t])


def aim_point_m(pose: Pose, z_m: float) -> np.ndarray:
    """Where the optical axis of `pose` meets the horizontal plane at height `z_m` (plant frame) [m];
    the point 100 m along the axis when it does not point down at that plane."""
    p = np.asarray(pose.position_m, float)
    d = np.asarray(pose.r_world_from_cam, float)[:, 2]
    if d[2] > -1e-3 or p[2] <= z_m:
        return p + 100.0 * d
    return p + d * ((z_m - p[2]) / d[2])


def pose_assignment(associator: Associator, association, pose: Pose, max_frac: float = 0.3,
                    min_modules: int = 4) -> dict[int, tuple[int, int]]:
    """Track id -> (row line, chain column) of this frame's detections from the model projected
    with a pose; {} when that is ambiguous.

    Every detection is matched to the nearest projected module centre of the inspected row. The
    result is accepted only when it is unambiguous: at least `min_modules` detections lie within
    `max_frac` of the projected column spacing of a module (each module used once), and they
    cover at least half of the detections near the row.

    Parameters
    ----------
    associator : the row's Associator (its chain, plant and camera)
    association : its Association of this frame (detections with track ids)
    pose : T_world_from_cam in the plant frame (predicted / dead-reckoned)
    max_frac : acceptance radius as a fraction of the projected column spacing [-]
    min_modules : fewest matched detections [-]
    """
    proj = _projected_row(associator, pose)
    if proj is None:
        return {}
    cells, uv, ok, spacing = proj
    dets = [x for x in association.detections if x.track_id >= 0]
    if not dets:
        return {}
    c = np.array([np.asarray(x.detection.center_px, float) for x in dets])
    d = np.linalg.norm(c[:, None, :] - uv[None, :, :], axis=2)
    d[:, ~ok] = np.inf
    j = np.argmin(d, axis=1)
    dmin = d[np.arange(len(dets)), j]
    near = dmin < spacing  # detections of the inspected row (neighbour rows are far)
    good = dmin < max_frac * spacing
    used: dict[int, int] = {}
    for i in np.argsort(dmin):
        if good[i] and int(j[i]) not in used:
            used[int(j[i])] = int(i)
    if len(used) < min_modules or len(used) < 0.5 * max(int(near.sum()), 1):
        return {}
    return {int(dets[i].track_id): (int(cells[cj][0]), int(cells[cj][1])) for cj, i in used.items()}


def pose_column_offset(associator: Associator, association, pose: Pose, min_modules: int = 4) -> float | None:
    """Median column offset [columns] of the associator's ids of this frame from the model projected
    with a pose: for each associated detection near the row, its chain column minus that of the
    nearest projected module of its line. None when fewer than `min_modules` can be compared.

    Unlike `pose_assignment` it needs no unambiguous match: a pose half a column off still tells
    an id 5 columns off from a right one.
    """
    proj = _projected_row(associator, pose)
    if proj is None:
        return None
    cells, uv, ok, spacing = proj
    line_of = np.array([c[0] for c in cells])
    k_of_cell = np.array([c[1] for c in cells])
    diffs = []
    for x in association.detections:
        lk = associator.track_k.get(x.track_id) if x.track_id is not None and x.track_id >= 0 else None
        if lk is None:
            continue
        sel = ok & (line_of == lk[0])
        if not sel.any():
            continue
        d = np.linalg.norm(uv[sel] - np.asarray(x.detection.center_px, float), axis=1)
        j = int(np.argmin(d))
        if d[j] < 2.0 * spacing:  # a module of the inspected row (neighbouring rows lie further away)
            diffs.append(lk[1] - int(k_of_cell[sel][j]))
    if len(diffs) < min_modules:
        return None
    return float(np.median(diffs))


# --------------------------------------------------------------------------- anchor confirmation


class AnchorConfirmation:
    """The expected bench end seen, associated and localized in N of the last W processed frames.

    A frame counts when the association reports the row's end in view (`bench_end`), the
    localizer accepted a PnP pose and the pose agrees with GNSS within the offset bound
    (`plausible`). A sliding window (W = 2 N by default) tolerates the odd frame where the
    detector misses the end column.
    """

    def __init__(self, frames_needed: int, window: int | None = None,
                 accept: Callable[[FrameResult], bool] | None = None) -> None:
        self.frames_needed = int(frames_needed)
        self.window = int(window or 2 * frames_needed)
        self._recent: list[bool] = []
        self.n_seen = 0
        self.last_counted = False  # whether the last frame counted
        # whether a frame's pose agrees with GNSS well enough (default: `plausible`; wider when a
        # row check follows and decides the row, `MissionController._anchor_accept`)
        self._accept = accept or (lambda r: bool(r.plausible))

    def counts(self, r: FrameResult) -> bool:
        """Whether frame `r` counts for the confirmation: the bench end in view, localized, accepted."""
        return bool(r.bench_end and r.estimate.status == "pnp" and self._accept(r))

    def update(self, r: FrameResult) -> bool:
        self.n_seen += 1
        self.last_counted = self.counts(r)
        self._recent = (self._recent + [self.last_counted])[-self.window:]
        return self.confirmed

    @property
    def count(self) -> int:
        return sum(self._recent)

    @property
    def confirmed(self) -> bool:
        return self.count >= self.frames_needed


# --------------------------------------------------------------------------- flight quality


class RowGeometryMetrics:
    """Standoff and view-angle error of a camera position w.r.t. a row of a plant.

    The standoff is the slant distance from the camera to the row's centre line (the line through
    the mid-height points of the bench ends), as the planner defines it; the view angle is the
    angle between the bench normal and the line of sight to the nearest centre-line point.
    """

    def __init__(self, plant: Plant, rp: RowPlan) -> None:
        g = row_geometry(plant, rp.row)
        self.a, self.b = g.left_m, g.right_m
        self.n = g.normals.mean(axis=0) / np.linalg.norm(g.normals.mean(axis=0))
        self.standoff_m = rp.standoff_m
        self.view_deg = rp.view_angle_deg

    def errors(self, cam_m: np.ndarray) -> tuple[float, float, float]:
        """(standoff error [m], view angle error [deg], along-row fraction [-]) of a camera position."""
        ab = self.b - self.a
        s = float(np.clip((cam_m - self.a) @ ab / (ab @ ab), 0.0, 1.0))
        p = self.a + s * ab
        los = np.asarray(cam_m, float) - p
        dist = float(np.linalg.norm(los))
        view = math.degrees(math.acos(float(np.clip(los @ self.n / max(dist, 1e-9), -1, 1))))
        return dist - self.standoff_m, view - self.view_deg, s


@dataclass(slots=True)
class FlightStats:
    """Accumulated flight-quality samples (controller-owned, single writer)."""

    setpoint_t_s: list = field(default_factory=list)  # send times during offboard (monotonic) [s]
    offboard_spans: list = field(default_factory=list)  # (t_start, t_end) of offboard phases
    standoff_err_m: list = field(default_factory=list)
    view_err_deg: list = field(default_factory=list)
    standoff_err_gnss_only_m: list = field(default_factory=list)
    err_t_s: list = field(default_factory=list)
    err_source: str = "truth"
    track_true_m: list = field(default_factory=list)  # (t, x, y, z) true camera in the model frame (sim)
    track_est_m: list = field(default_factory=list)  # (t, x, y, z) filtered camera position
    detector_ms: list = field(default_factory=list)
    frame_t_s: list = field(default_factory=list)
    offset_m: list = field(default_factory=list)  # (t, ox, oy, oz)

    def setpoint_rate_and_gap(self) -> tuple[float, float, float]:
        """(mean rate [Hz], p99 gap [s], max gap [s]) of the setpoints sent while in offboard."""
        t = np.asarray(self.setpoint_t_s, float)
        if t.size < 3:
            return math.nan, math.nan, math.nan
        gaps = []
        span = 0.0
        for a, b in self.offboard_spans:
            tt = t[(t >= a) & (t <= b)]
            if tt.size >= 2:
                gaps.append(np.diff(tt))
                span += tt[-1] - tt[0]
        if not gaps:
            return math.nan, math.nan, math.nan
        g = np.concatenate(gaps)
        return float(g.size / span) if span > 0 else math.nan, float(np.percentile(g, 99)), float(g.max())


def camera_position_from_telemetry(plant: Plant, tel: TelemetrySample) -> np.ndarray | None:
    """GNSS camera position in the plant frame (the camera sits at the vehicle position)."""
    if not np.isfinite([tel.lat_deg, tel.lon_deg, tel.alt_m]).all():
        return None
    return np.asarray(plant.frame.to_enu(tel.lon_deg, tel.lat_deg, tel.alt_m), float).reshape(3)


def gimbal_rotation(tel: TelemetrySample) -> np.ndarray | None:
    if not np.isfinite([tel.gimbal_yaw_deg, tel.gimbal_pitch_deg]).all():
        return None
    return camera_rotation_from_gimbal(tel.gimbal_yaw_deg, tel.gimbal_pitch_deg,
                                       tel.gimbal_roll_deg if np.isfinite(tel.gimbal_roll_deg) else 0.0)

"""Per-frame localization: correspondences -> EPnP -> filter -> a frozen pose estimate.

    detections --(associator: structure, anchors, tracking, association)--> correspondences
    correspondences --(estimate_pose: EPnP)--> PnP pose + eps_r
    telemetry (GNSS position/velocity, gimbal attitude) + PnP --(PaperKalman | BiasEkf)--> pose

`Localizer.process` accepts either ready 2D-3D correspondences (anything with `module_ids`,
`image_px` (N, 2) and `world_m` (N, 3): the per-frame association result) or a `Detections`
object, which it hands to the associator given at construction. The associator is any
callable `(frame_index, t_s, detections, image, predicted_pose) -> correspondences`, so the
vision stages stay independent of this module. Pure and synchronous: no asyncio, no files,
no simulator truth -- only frames, telemetry and the plant model.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace
from typing import Callable, Protocol, Sequence

import numpy as np

from inspector.camera import CameraModel, camera_rotation_from_gimbal
from inspector.estimation.kalman import BiasEkf, BiasEkfParams, PaperKalman, PaperKalmanParams, PoseFilter
from inspector.estimation.pnp import (PnPResult, estimate_pose, rect_centre_offsets_px, refine_with_tilt_prior,
                                      reprojection_residuals_px, tilt_error_deg)
from inspector.geo import ned_to_enu
from inspector.types import Detections, Pose


class CorrespondenceSet(Protocol):
    """What the association stage hands to PnP for one frame."""

    module_ids: Sequence[str]
    image_px: np.ndarray  # (N, 2) distorted pixels
    world_m: np.ndarray  # (N, 3) plant model frame


@dataclass(frozen=True, slots=True)
class Correspondences:
    """Concrete 2D-3D correspondences (module centres or corners) of one frame."""

    module_ids: tuple[str, ...]
    image_px: np.ndarray
    world_m: np.ndarray

    def __post_init__(self) -> None:
        ip = np.asarray(self.image_px, float).reshape(-1, 2)
        wm = np.asarray(self.world_m, float).reshape(-1, 3)
        if ip.shape[0] != wm.shape[0] or len(self.module_ids) != ip.shape[0]:
            raise ValueError(f"correspondences: {len(self.module_ids)} ids, {ip.shape[0]} image points, "
                             f"{wm.shape[0]} world points must agree")
        object.__setattr__(self, "image_px", ip)
        object.__setattr__(self, "world_m", wm)


Associator = Callable[[int, float, Detections, "np.ndarray | None", "Pose | None"], CorrespondenceSet]


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    """Autopilot telemetry at one time, as in telemetry.csv (DESIGN.md); NaN = not available.

    Angles in degrees (aircraft Z-Y-X, yaw from north); gimbal angles absolute (earth frame),
    pitch negative = down; velocity NED [m/s]; alt_m WGS84 ellipsoidal height.
    """

    t_s: float
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_m: float = math.nan
    vn_m_s: float = math.nan
    ve_m_s: float = math.nan
    vd_m_s: float = math.nan
    roll_deg: float = math.nan
    pitch_deg: float = math.nan
    yaw_deg: float = math.nan
    gimbal_roll_deg: float = math.nan
    gimbal_pitch_deg: float = math.nan
    gimbal_yaw_deg: float = math.nan

    @staticmethod
    def from_row(row: dict) -> "TelemetrySample":
        """From a telemetry.csv row (strings or numbers); missing/empty fields become NaN."""
        def f(k):
            v = row.get(k, "")
            try:
                return float(v) if v not in ("", None) else math.nan
            except ValueError:
                return math.nan
        return TelemetrySample(*(f(fl.name) for fl in fields(TelemetrySample)))


#: detectors whose module centre is the centre of a minimum-area rectangle around the mask
RECT_CENTRE_METHODS = ("unet", "yolo")


@dataclass(frozen=True, slots=True)
class LocalizerParams:
    """Localizer settings (mirrors config [localization]).

    filter : "paper" (PaperKalman) or "ekf" (BiasEkf)
    sigma, th_r_factor, th_d_m, th_r_px : the paper's weight rule (PaperKalman) and th_d (both)
    pnp_refine : False, "lm" or "vvs" refinement after EPnP
    reject_outliers : iterative residual-based outlier rejection in PnP
    outlier_px : smallest residual counted as an outlier [px]
    min_points : fewest correspondences for a PnP attempt
    rect_centres : correct the module centres of detectors that report minimum-area-rectangle
        centres (`Detections.method` in `RECT_CENTRE_METHODS`: U-Net, YOLO) for perspective after
        a first PnP (`rect_centre_offsets_px`) and solve again (in the tilt-prior refinement where
        that applies, else a second PnP). The PnP covariance (bias EKF) stays the first solve's,
        without the prior: the larger of the two. Never applied to corner
        correspondences (the edge method), to exact centres (truth quads: the diagonals'
        intersection) or to correspondences handed in ready-made.
    tilt_prior_deg : standard deviation of the telemetry's camera tilt (gimbal/IMU roll and pitch)
        used as a prior on the PnP rotation (`refine_with_tilt_prior`) [deg]; 0 = off. The image
        points' deviation is the PnP's eps_r (at least 0.5 px). Applied only to telemetry with a
        finite gimbal pitch and roll (a vehicle without a gimbal reports neither).
    tilt_gate_deg : the prior is not applied when PnP and telemetry disagree on the tilt by more
        than this (a telemetry fault or a wrong association, not noise) [deg]
    ekf : BiasEkf noise parameters (th_d_m above overrides ekf.th_d_m)
    """

    filter: str = "paper"
    sigma: float = 0.16
    th_r_factor: float = 2.0
    th_d_m: float = 10.0
    th_r_px: float | None = None
    pnp_refine: bool | str = False
    reject_outliers: bool = True
    outlier_px: float = 8.0
    min_points: int = 4
    rect_centres: bool = True
    tilt_prior_deg: float = 0.2
    tilt_gate_deg: float = 2.0
    ekf: BiasEkfParams = field(default_factory=BiasEkfParams)

    def __post_init__(self) -> None:
        if self.filter not in ("paper", "ekf", "bias_ekf"):
            raise ValueError(f"localization.filter = {self.filter!r}: expected 'paper' or 'ekf'")
        if not (self.tilt_prior_deg >= 0 and self.tilt_gate_deg > 0):
            raise ValueError(f"tilt_prior_deg = {self.tilt_prior_deg} must be >= 0 and tilt_gate_deg = "
                             f"{self.tilt_gate_deg} > 0")
        if self.min_points < 4:
            raise ValueError(f"min_points = {self.min_points} must be >= 4")

    @staticmethod
    def from_config(section) -> "LocalizerParams":
        """From `inspector.config.LocalizationSection` (or anything with the same attributes)."""
        return LocalizerParams(filter=section.filter, sigma=section.sigma, th_r_factor=section.th_r_factor,
                               th_d_m=section.th_d_m, pnp_refine="lm" if section.pnp_refine else False,
                               rect_centres=section.rect_centre_correction,
                               tilt_prior_deg=section.tilt_prior_deg)

    def make_filter(self) -> PoseFilter:
        if self.filter == "paper":
            return PaperKalman(PaperKalmanParams(sigma=self.sigma, th_r_factor=self.th_r_factor,
                                                 th_r_px=self.th_r_px, th_d_m=self.th_d_m))
        return BiasEkf(replace(self.ekf, th_d_m=self.th_d_m))


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """The localizer's output for one frame.

    pose : filtered T_world_from_cam (plant model frame), None before any measurement
    pose_pnp : this frame's PnP pose, None when PnP was not possible
    covariance : (6, 6) [rotation (rad), position (m)] from BiasEkf, None for PaperKalman
    n_points : correspondences used by PnP (inliers)
    eps_r_px : RMS reprojection error of the PnP pose [px] (nan without PnP)
    status : "pnp" (PnP accepted), "rejected" (PnP rejected by the filter), "predicted"
        (visual lock, no PnP this frame), "gnss" (no visual lock yet: GNSS and gimbal only),
        "none" (no measurement yet)
    reason : why PnP was not possible or was rejected ("" otherwise)
    w_pnp : filter weight of the PnP (paper's w_PnP; 1/0 for BiasEkf)
    eps_d_m : distance of the PnP position from the predicted state [m]
    th_r_px : reprojection threshold in force [px] (paper filter)
    timings_ms : per stage, e.g. {"assoc": .., "pnp": .., "filter": .., "total": ..}
    module_ids : ids of the correspondences used (inliers)
    gnss_position_m : GNSS position converted into the plant frame (nan when absent)
    """

    frame_index: int
    t_s: float
    pose: Pose | None
    pose_pnp: Pose | None
    covariance: np.ndarray | None
    n_points: int
    eps_r_px: float
    status: str
    reason: str = ""
    w_pnp: float = 0.0
    eps_d_m: float = math.nan
    th_r_px: float = math.nan
    timings_ms: dict = field(default_factory=dict)
    module_ids: tuple[str, ...] = ()
    gnss_position_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))


class Localizer:
    """Per-frame localizer: PnP on associated correspondences fused with telemetry.

    Parameters
    ----------
    plant : the plant model the app was given (its frame is the output frame)
    cam : camera model of the frames
    params : LocalizerParams
    associator : callable (frame_index, t_s, detections, image, predicted_pose) ->
        correspondences; needed only when `process` receives `Detections`
    camera_mount : (3, 3) rotation from the axes of the camera whose attitude the telemetry's gimbal
        angles give to this camera's axes (R_gimbalcam_from_cam; e.g. the H20T thermal camera beside
        the gimbal's wide camera, `inspector.thermal.camera_mount`); None = the same camera
    """

    def __init__(self, plant, cam: CameraModel, params: LocalizerParams = LocalizerParams(),
                 associator: Associator | None = None, camera_mount: np.ndarray | None = None) -> None:
        self.plant = plant
        self.cam = cam
        self.params = params
        self.associator = associator
        self.camera_mount = None if camera_mount is None else np.asarray(camera_mount, float).reshape(3, 3)
        self.filter: PoseFilter = params.make_filter()
        # the PnP covariance (12 extra projections) feeds only the bias EKF; the paper's filter
        # weighs PnP by eps_r alone
        self._pnp_cov = params.filter != "paper"
        self._last_t_s = -math.inf

    # ---------------------------------------------------------------- telemetry
    def telemetry_to_model(self, tel: TelemetrySample) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """(GNSS position in the plant frame [m], ENU velocity [m/s], gimbal R_world_from_cam) or Nones."""
        pos = vel = rot = None
        if np.isfinite([tel.lat_deg, tel.lon_deg, tel.alt_m]).all():
            pos = np.asarray(self.plant.frame.to_enu(tel.lon_deg, tel.lat_deg, tel.alt_m), float).reshape(3)
        if np.isfinite([tel.vn_m_s, tel.ve_m_s, tel.vd_m_s]).all():
            vel = ned_to_enu([tel.vn_m_s, tel.ve_m_s, tel.vd_m_s])
        if np.isfinite([tel.gimbal_yaw_deg, tel.gimbal_pitch_deg]).all():
            roll = tel.gimbal_roll_deg if np.isfinite(tel.gimbal_roll_deg) else 0.0
            rot = camera_rotation_from_gimbal(tel.gimbal_yaw_deg, tel.gimbal_pitch_deg, roll)
            if self.camera_mount is not None:
                rot = rot @ self.camera_mount
        return pos, vel, rot

    def predicted_pose(self, t_s: float) -> Pose | None:
        """The filter's pose propagated to `t_s` without changing the filter (for association priors)."""
        st = self.filter.state
        if not st.initialised:
            return None
        dt = max(0.0, t_s - st.t_s) if np.isfinite(st.t_s) else 0.0
        return Pose(st.r_world_from_cam, st.position_m + st.velocity_m_s * dt)

    def reseed(self, t_s: float, pose: Pose) -> None:
        """Restart the filter at `pose` (visual lock, no velocity until the next telemetry): the
        ids its PnP poses came from were found shifted, and its state had followed them."""
        self.filter = self.params.make_filter()
        self.filter.predict(t_s)
        self.filter.update_pnp(t_s, pose, 1.0, None)

    def _pnp(self, image_px: np.ndarray, world_m: np.ndarray) -> PnPResult:
        p = self.params
        return estimate_pose(image_px, world_m, self.cam, refine=p.pnp_refine, min_points=p.min_points,
                             reject_outliers=p.reject_outliers, outlier_px=p.outlier_px,
                             with_covariance=self._pnp_cov)

    def _tilt_refined(self, res: PnPResult, img: np.ndarray, world: np.ndarray, up_cam: np.ndarray) -> PnPResult:
        """`res` refined on `img` (its inliers) with the telemetry's up direction as a tilt prior."""
        keep = res.inliers if res.inliers is not None else np.ones(len(img), bool)
        pose = refine_with_tilt_prior(self.cam, res.pose, img[keep], world[keep], up_cam,
                                      self.params.tilt_prior_deg, max(res.eps_r_px, 0.5))
        resid = reprojection_residuals_px(self.cam, pose, img, world)
        eps = float(np.sqrt(np.mean(resid[keep] ** 2)))
        return replace(res, pose=pose, eps_r_px=eps, method=res.method + "+tilt", residuals_px=resid)

    def _centre_corners(self, corr: CorrespondenceSet) -> np.ndarray | None:
        """(N, 4, 3) model corners of the modules whose centres `corr` holds, None when a point
        is not a module centre of the plant (e.g. corners, or points of another model)."""
        try:
            idx = np.array([self.plant.index(m) for m in corr.module_ids], int)
        except (KeyError, ValueError):
            return None
        if idx.size != len(corr.world_m) or not np.allclose(self.plant.centers_m[idx], corr.world_m, atol=1e-6):
            return None
        return self.plant.corners_m[idx]

    # ---------------------------------------------------------------- main entry
    def process(self, frame_index: int, t_s: float, observations: Detections | CorrespondenceSet | None,
                telemetry: TelemetrySample | None = None, image: np.ndarray | None = None) -> PoseEstimate:
        """Localize one frame.

        Parameters
        ----------
        frame_index : frame number (frames.csv)
        t_s : capture time of the frame [s], monotonic
        observations : correspondences of this frame, or Detections (then the associator runs),
            or None (no vision this frame)
        telemetry : the telemetry sample at (or interpolated to) the frame time, or None
        image : the frame (BGR uint8) for associators that track with optical flow
        """
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        if isinstance(observations, Detections):
            for k, v in observations.timings_ms.items():
                timings[f"det_{k}"] = float(v)
        if t_s < self._last_t_s:
            raise ValueError(f"frame {frame_index}: t_s = {t_s} goes back in time (last {self._last_t_s})")
        self._last_t_s = t_s
        gnss_pos = np.full(3, np.nan)
        rot = None
        # 1. telemetry
        ta = time.perf_counter()
        if telemetry is not None:
            pos, vel, rot = self.telemetry_to_model(telemetry)
            if pos is not None:
                gnss_pos = pos
            t_tel = min(float(telemetry.t_s), t_s) if np.isfinite(telemetry.t_s) else t_s
            self.filter.update_gnss(t_tel, pos, vel, rot)
        self.filter.predict(t_s)
        # 2. association
        tb = time.perf_counter()
        corr = observations
        if isinstance(observations, Detections):
            if self.associator is None:
                raise ValueError("Localizer.process got Detections but no associator was given")
            corr = self.associator(frame_index, t_s, observations, image, self.predicted_pose(t_s))
        tc = time.perf_counter()
        timings["assoc"] = (tc - tb) * 1e3
        # 3. PnP
        res: PnPResult | None = None
        ids: tuple[str, ...] = ()
        reason = ""
        if corr is None or len(corr.module_ids) == 0:
            reason = "no correspondences"
        else:
            img = np.asarray(corr.image_px, float).reshape(-1, 2)
            world = np.asarray(corr.world_m, float).reshape(-1, 3)
            res = self._pnp(img, world)
            fixed = None
            if (res.ok and self.params.rect_centres and getattr(corr, "kind", "center") == "center"
                    and isinstance(observations, Detections) and observations.method in RECT_CENTRE_METHODS):
                corners = self._centre_corners(corr)
                if corners is not None:
                    fixed = img - rect_centre_offsets_px(self.cam, res.pose, corners)
            # a tilt measurement needs the gimbal's pitch and roll (a fixed-mount fallback leaves roll NaN)
            measured = telemetry is not None and bool(np.isfinite([telemetry.gimbal_pitch_deg,
                                                                   telemetry.gimbal_roll_deg]).all())
            up_cam = rot.T @ np.array([0.0, 0.0, 1.0]) if (rot is not None and measured) else None
            if (res.ok and up_cam is not None and self.params.tilt_prior_deg > 0
                    and tilt_error_deg(res.pose, up_cam) <= self.params.tilt_gate_deg):
                # one Gauss-Newton solve from the first pose takes the corrected centres too
                res = self._tilt_refined(res, img if fixed is None else fixed, world, up_cam)
            elif fixed is not None:
                again = self._pnp(fixed, world)
                res = again if again.ok else res
            if res.ok:
                keep = res.inliers if res.inliers is not None else np.ones(len(corr.module_ids), bool)
                ids = tuple(m for m, k in zip(corr.module_ids, keep) if k)
            else:
                reason = res.reason
        td = time.perf_counter()
        timings["pnp"] = (td - tc) * 1e3
        # 4. filter
        w, eps_d, th_r = 0.0, math.nan, math.nan
        status = ""
        if res is not None and res.ok:
            dec = self.filter.update_pnp(t_s, res.pose, res.eps_r_px, res.cov)
            w, eps_d, th_r = dec.weight, dec.eps_d_m, dec.th_r_px
            status = "pnp" if dec.accepted else "rejected"
            reason = dec.reason
        st = self.filter.state
        if not status:
            status = "none" if not st.initialised else ("predicted" if st.visual_lock else "gnss")
        te = time.perf_counter()
        timings["filter"] = (te - td) * 1e3 + (tb - ta) * 1e3
        # + the detector's own total (its stages when it reports none): det_total is already the
        # sum of det_pre/det_infer/det_post, which must not be counted a second time
        det_stages = {k: v for k, v in timings.items() if k.startswith("det_")}
        det_ms = det_stages.get("det_total", sum(det_stages.values()))
        timings["total"] = (te - t0) * 1e3 + det_ms
        cov = None
        if st.covariance is not None and st.rotation_cov_rad2 is not None:
            cov = np.zeros((6, 6))
            cov[:3, :3] = st.rotation_cov_rad2
            cov[3:, 3:] = st.covariance[:3, :3]
        return PoseEstimate(frame_index, t_s, st.pose if st.initialised else None,
                            res.pose if (res is not None and res.ok) else None, cov,
                            res.n_points if res is not None and res.ok else 0,
                            res.eps_r_px if res is not None and res.ok else math.nan, status, reason,
                            float(w), float(eps_d), float(th_r), timings, ids, gnss_pos)

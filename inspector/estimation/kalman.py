"""State estimation: the paper's simplified Kalman filter and a proper bias-aware EKF.

Both filters share one interface (`PoseFilter`):
``predict(t_s)``, ``update_gnss(t_s, position_m, velocity_m_s, r_world_from_cam=None)``,
``update_pnp(t_s, pose, eps_r_px, cov=None) -> PnPDecision`` and ``state -> FilterState``.
All positions are in the plant-model ENU frame (the application converts GNSS lat/lon/alt
with ``plant.frame.to_enu``); velocities are ENU [m/s]; orientations are R_world_from_cam.

`PaperKalman` -- section "Continuous Localization" of Kozak et al.
-----------------------------------------------------------------
State X = [x y z vx vy vz ox oy oz], F(dt) constant velocity (position += v dt, orientation
constant), H = I, a diagonal gain K = diag(w_PnP x3, w_vel x3, w_PnP x3):

    X = X_pred + K (Z - X_pred)
    w_vel = 1 on the GNSS velocity
    w_PnP = 0                           if eps_r > th_r or eps_d > th_d
            min(th_r / eps_r * sigma, 2 sigma)  otherwise
    th_r = 2 median(eps_r of all PnP estimates so far), sigma = 0.16, th_d = 10 m

Because K is diagonal and H = I, the GNSS-velocity part and the PnP part of one update are
independent, so `update_gnss` and `update_pnp` may be called separately (in any order) and
give exactly the paper's joint update.

Where the paper had to be interpreted (documented in docs/localization.md too):
* Orientation (ox, oy, oz) is a rotation vector. Blending it component-wise is wrong near
  +-180 deg (the wrap) and for large rotations; we apply the gain on the manifold:
  R = exp(w log(R_meas R_pred^T)) R_pred, i.e. the innovation is the rotation from the state
  to the measurement and the state moves the fraction w along the geodesic. For small
  innovations this equals the paper's component-wise update.
* eps_d is the 3D distance between the PnP position and the state predicted to the frame time
  (the paper says both "the predicted state" and "the last state estimate X_{k-1}"; the
  prediction is X_{k-1} moved by v dt, which avoids a speed-dependent bias of up to
  0.33 m per frame).
* "median of all PnP estimates so far" includes the current one and every PnP that produced
  a pose, accepted or not. th_r may instead be fixed (`th_r_px`), as the paper recommends
  once a plant has been characterised.
* Initialisation: until the first PnP the state follows GNSS (position, velocity) and the
  gimbal attitude (orientation) -- the paper's filter has no GNSS position input, so this
  is the only way to have a pose before visual lock. The first PnP that passes the
  eps_r threshold (and eps_d, measured against the GNSS-following state) is taken with
  weight 1 ("visual lock"); from then on GNSS positions are ignored.

`BiasEkf` -- a proper linear Kalman filter (filterpy) plus an orientation filter
---------------------------------------------------------------------------------
State [p(3), v(3), b(3)]: camera position in the model frame, velocity, and the GNSS-to-model
offset b (GNSS position expressed in the model frame minus the true model-frame position:
the rigid model error plus the slowly varying GNSS bias). Process: white acceleration (PSD
`q_acc`), bias random walk (PSD `q_bias`). Measurements: PnP position (H = [I 0 0], R from
the PnP geometry plus a model-error floor), GNSS position (H = [I 0 I]), GNSS velocity
(H = [0 I 0]). PnP outliers are gated by the Mahalanobis distance (chi-square) and th_d.
Orientation is filtered separately as an error-state filter on SO(3) with its own 3x3
covariance (random-walk model), updated by PnP rotations with the PnP rotation covariance.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from inspector.estimation.pnp import so3_exp, so3_log
from inspector.types import Pose


# --------------------------------------------------------------------------- shared types
@dataclass(frozen=True, slots=True)
class FilterState:
    """Estimated camera state at `t_s`.

    covariance : (9, 9) of [p, v, b] for BiasEkf (m, m/s, m), None for PaperKalman
    bias_m : GNSS-to-model offset estimate (BiasEkf) or None
    rotation_cov_rad2 : (3, 3) orientation covariance (world-frame perturbation) or None
    initialised : False until any measurement arrived (then position etc. are zeros)
    visual_lock : True once a PnP measurement has been accepted
    """

    t_s: float
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    r_world_from_cam: np.ndarray
    covariance: np.ndarray | None = None
    bias_m: np.ndarray | None = None
    rotation_cov_rad2: np.ndarray | None = None
    initialised: bool = False
    visual_lock: bool = False

    @property
    def pose(self) -> Pose:
        return Pose(self.r_world_from_cam, self.position_m)


@dataclass(frozen=True, slots=True)
class PnPDecision:
    """What a filter did with one PnP measurement.

    weight : the paper's w_PnP (PaperKalman) or 1 / 0 accepted flag as float (BiasEkf)
    accepted : the measurement changed the state
    eps_d_m : distance of the PnP position from the predicted state [m] (nan before init)
    th_r_px : reprojection threshold in force [px]
    reason : "" when accepted, else "eps_r > th_r", "eps_d > th_d", "mahalanobis gate", ...
    """

    weight: float
    accepted: bool
    eps_d_m: float
    th_r_px: float
    reason: str = ""


class PoseFilter(Protocol):
    """The interface both filters implement."""

    def predict(self, t_s: float) -> None: ...

    def update_gnss(self, t_s: float, position_m: np.ndarray | None, velocity_m_s: np.ndarray | None,
                    r_world_from_cam: np.ndarray | None = None) -> None: ...

    def update_pnp(self, t_s: float, pose: Pose, eps_r_px: float, cov: np.ndarray | None = None) -> PnPDecision: ...

    @property
    def state(self) -> FilterState: ...


def blend_rotation(r_state: np.ndarray, r_meas: np.ndarray, weight: float) -> np.ndarray:
    """Move `r_state` the fraction `weight` along the geodesic towards `r_meas` (no wrap issues)."""
    return so3_exp(weight * so3_log(r_meas @ r_state.T)) @ r_state


def _vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite 3-vector, got {v!r}")
    return a


class _ThresholdHistory:
    """Running median of all eps_r seen so far (sorted insertion, O(N) per insert, N ~ 1e3)."""

    def __init__(self) -> None:
        self._sorted: list[float] = []

    def add(self, eps_r_px: float) -> None:
        bisect.insort(self._sorted, float(eps_r_px))

    def median(self) -> float:
        s = self._sorted
        n = len(s)
        if n == 0:
            return float("nan")
        return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


# --------------------------------------------------------------------------- paper filter
@dataclass(frozen=True, slots=True)
class PaperKalmanParams:
    """Parameters of the paper's filter (defaults from the paper's "Settings").

    sigma : sensitivity factor of the PnP weight [-]
    th_r_factor : th_r = th_r_factor * median(eps_r) [-]
    th_r_px : fixed reprojection threshold [px] instead of the running median (None: running)
    th_d_m : distance threshold [m]
    w_vel : gain on the GNSS velocity [-]
    lock_with_full_weight : take the first accepted PnP with weight 1 (see module docstring)
    """

    sigma: float = 0.16
    th_r_factor: float = 2.0
    th_r_px: float | None = None
    th_d_m: float = 10.0
    w_vel: float = 1.0
    lock_with_full_weight: bool = True

    def __post_init__(self) -> None:
        if not (0 < self.sigma <= 1.0):
            raise ValueError(f"sigma = {self.sigma} must be in (0, 1] (gains above 1 are clipped to 1)")
        if self.th_r_factor <= 0 or self.th_d_m <= 0:
            raise ValueError("th_r_factor and th_d_m must be > 0")
        if self.th_r_px is not None and self.th_r_px <= 0:
            raise ValueError(f"th_r_px = {self.th_r_px} must be > 0")
        if not (0 <= self.w_vel <= 1):
            raise ValueError(f"w_vel = {self.w_vel} must be in [0, 1]")


def paper_pnp_weight(eps_r_px: float, eps_d_m: float, th_r_px: float, th_d_m: float, sigma: float) -> float:
    """The paper's w_PnP: 0 beyond a threshold, else min(th_r / eps_r * sigma, 2 sigma).

    A gain above 1 would overshoot the measurement, so for sigma > 0.5 (outside the paper) the
    weight is also clipped to 1.
    """
    if not np.isfinite(eps_r_px) or eps_r_px > th_r_px or eps_d_m > th_d_m:
        return 0.0
    if eps_r_px <= 0.0:
        return min(2.0 * sigma, 1.0)
    return float(min(th_r_px / eps_r_px * sigma, 2.0 * sigma, 1.0))


class PaperKalman:
    """The paper's simplified Kalman filter with diagonal gain (see module docstring)."""

    def __init__(self, params: PaperKalmanParams = PaperKalmanParams()) -> None:
        self.params = params
        self._t_s: float | None = None
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._r = np.eye(3)
        self._initialised = False
        self._lock = False
        self._history = _ThresholdHistory()

    def predict(self, t_s: float) -> None:
        """Constant-velocity prediction to `t_s`; never predicts backwards in time."""
        if self._t_s is None:
            self._t_s = float(t_s)
            return
        dt = float(t_s) - self._t_s
        if dt > 0:
            self._p = self._p + self._v * dt
            self._t_s = float(t_s)

    def update_gnss(self, t_s: float, position_m, velocity_m_s, r_world_from_cam=None) -> None:
        """GNSS velocity with gain w_vel; GNSS position and gimbal attitude only before visual lock."""
        self.predict(t_s)
        if velocity_m_s is not None:
            v = _vec3(velocity_m_s, "velocity_m_s")
            self._v = self._v + self.params.w_vel * (v - self._v)
        if not self._lock:
            if position_m is not None:
                self._p = _vec3(position_m, "position_m")
                self._initialised = True
            if r_world_from_cam is not None:
                self._r = np.asarray(r_world_from_cam, float)

    def th_r_px(self) -> float:
        """Reprojection threshold in force [px]."""
        if self.params.th_r_px is not None:
            return self.params.th_r_px
        return self.params.th_r_factor * self._history.median()

    def update_pnp(self, t_s: float, pose: Pose, eps_r_px: float, cov=None) -> PnPDecision:
        """Blend a PnP pose with the paper's w_PnP (cov is ignored by this filter)."""
        self.predict(t_s)
        eps_r = float(eps_r_px)
        if np.isfinite(eps_r):
            self._history.add(eps_r)
        th_r = self.th_r_px()
        if not self._initialised:
            eps_d = float("nan")
            w = paper_pnp_weight(eps_r, 0.0, th_r, self.params.th_d_m, self.params.sigma)
        else:
            eps_d = float(np.linalg.norm(pose.position_m - self._p))
            w = paper_pnp_weight(eps_r, eps_d, th_r, self.params.th_d_m, self.params.sigma)
        if w <= 0.0:
            reason = "eps_r > th_r" if not (np.isfinite(eps_r) and eps_r <= th_r) else "eps_d > th_d"
            return PnPDecision(0.0, False, eps_d, th_r, reason)
        gain = 1.0 if (not self._lock and self.params.lock_with_full_weight) else w
        self._p = self._p + gain * (np.asarray(pose.position_m, float) - self._p)
        self._r = blend_rotation(self._r, np.asarray(pose.r_world_from_cam, float), gain)
        self._initialised = True
        self._lock = True
        return PnPDecision(w, True, eps_d, th_r)

    @property
    def state(self) -> FilterState:
        return FilterState(self._t_s if self._t_s is not None else float("nan"), self._p.copy(), self._v.copy(),
                           self._r.copy(), None, None, None, self._initialised, self._lock)


# --------------------------------------------------------------------------- proper filter
@dataclass(frozen=True, slots=True)
class BiasEkfParams:
    """Noise model of `BiasEkf`.

    q_acc : white-acceleration PSD per axis [m^2/s^3]
    q_bias : GNSS-to-model offset random-walk PSD per axis [m^2/s]
    q_rot : orientation random-walk PSD per axis [rad^2/s] (gimbal and attitude motion)
    gnss_pos_sigma_m : GNSS position white noise per axis [m]
    gnss_vel_sigma_m_s : GNSS velocity noise per axis [m/s]
    bias_prior_sigma_m : prior std of the GNSS-to-model offset [m] (H-Alt: up to ~3 m)
    vel_prior_sigma_m_s : prior velocity std [m/s]
    pnp_floor_m : added to the PnP position std (model imprecision, ~per-bench jitter) [m]
    pnp_rot_floor_rad : added to the PnP rotation std [rad]
    pnp_fallback_sigma_m : PnP position std when no covariance is given [m]
    gate_chi2 : Mahalanobis gate on the 3-dof PnP position innovation
    th_d_m : hard distance gate like the paper's th_d [m]
    relock_after : consecutive rejected PnPs after which the position covariance is inflated
    """

    q_acc: float = 0.5
    q_bias: float = 1e-4
    q_rot: float = 1e-3
    gnss_pos_sigma_m: float = 0.5
    gnss_vel_sigma_m_s: float = 0.1
    bias_prior_sigma_m: float = 5.0
    vel_prior_sigma_m_s: float = 3.0
    pnp_floor_m: float = 0.1
    pnp_rot_floor_rad: float = float(np.radians(0.2))
    pnp_fallback_sigma_m: float = 0.3
    gate_chi2: float = 16.27  # chi2.ppf(0.999, 3)
    th_d_m: float = 10.0
    relock_after: int = 15

    def __post_init__(self) -> None:
        for name in ("q_acc", "q_bias", "q_rot", "gnss_pos_sigma_m", "gnss_vel_sigma_m_s", "bias_prior_sigma_m",
                     "vel_prior_sigma_m_s", "pnp_fallback_sigma_m", "gate_chi2", "th_d_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BiasEkfParams.{name} = {getattr(self, name)} must be > 0")
        if self.pnp_floor_m < 0 or self.pnp_rot_floor_rad < 0:
            raise ValueError("pnp floors must be >= 0")


def _cv_q(dt: float, q_acc: float, q_bias: float) -> np.ndarray:
    """Discrete process noise of [p, v, b] for white acceleration and bias random walk."""
    q = np.zeros((9, 9))
    i3 = np.eye(3)
    q[:3, :3] = q_acc * dt**3 / 3 * i3
    q[:3, 3:6] = q[3:6, :3] = q_acc * dt**2 / 2 * i3
    q[3:6, 3:6] = q_acc * dt * i3
    q[6:, 6:] = q_bias * dt * i3
    return q


class BiasEkf:
    """Position/velocity/GNSS-offset Kalman filter (filterpy) + SO(3) orientation filter."""

    H_PNP = np.hstack([np.eye(3), np.zeros((3, 6))])
    H_GNSS_POS = np.hstack([np.eye(3), np.zeros((3, 3)), np.eye(3)])
    H_GNSS_VEL = np.hstack([np.zeros((3, 3)), np.eye(3), np.zeros((3, 3))])

    def __init__(self, params: BiasEkfParams = BiasEkfParams()) -> None:
        from filterpy.kalman import KalmanFilter

        self.params = params
        self._kf = KalmanFilter(dim_x=9, dim_z=3)
        self._kf.x = np.zeros((9, 1))
        self._kf.P = np.eye(9)
        self._t_s: float | None = None
        self._initialised = False
        self._lock = False
        self._r = np.eye(3)
        self._r_cov: np.ndarray | None = None  # None until an orientation is known
        self._rejects = 0

    # ---------------------------------------------------------------- helpers
    def _init_prior(self, p: np.ndarray, p_cov: np.ndarray, from_gnss: bool) -> None:
        pr = self.params
        x = np.zeros(9)
        P = np.zeros((9, 9))
        sb2 = pr.bias_prior_sigma_m**2
        P[3:6, 3:6] = pr.vel_prior_sigma_m_s**2 * np.eye(3)
        P[6:, 6:] = sb2 * np.eye(3)
        if from_gnss:
            # z = p + b with b ~ N(0, sb2): p = z - b
            x[:3] = p
            P[:3, :3] = p_cov + sb2 * np.eye(3)
            P[:3, 6:] = P[6:, :3] = -sb2 * np.eye(3)
        else:
            x[:3] = p
            P[:3, :3] = p_cov
        self._kf.x = x.reshape(9, 1)
        self._kf.P = P
        self._initialised = True

    def predict(self, t_s: float) -> None:
        """Propagate [p, v, b] and the orientation covariance to `t_s` (never backwards)."""
        if self._t_s is None:
            self._t_s = float(t_s)
            return
        dt = float(t_s) - self._t_s
        if dt <= 0:
            return
        self._t_s = float(t_s)
        if self._initialised:
            f = np.eye(9)
            f[:3, 3:6] = dt * np.eye(3)
            self._kf.predict(F=f, Q=_cv_q(dt, self.params.q_acc, self.params.q_bias))
        if self._r_cov is not None:
            self._r_cov = self._r_cov + self.params.q_rot * dt * np.eye(3)

    def update_gnss(self, t_s: float, position_m, velocity_m_s, r_world_from_cam=None) -> None:
        """Fuse GNSS position (through the bias state) and velocity; attitude prior before lock."""
        self.predict(t_s)
        pr = self.params
        if position_m is not None:
            z = _vec3(position_m, "position_m")
            r = pr.gnss_pos_sigma_m**2 * np.eye(3)
            if not self._initialised:
                self._init_prior(z, r, from_gnss=True)
            else:
                self._kf.update(z.reshape(3, 1), R=r, H=self.H_GNSS_POS)
        if velocity_m_s is not None:
            z = _vec3(velocity_m_s, "velocity_m_s")
            if self._initialised:
                self._kf.update(z.reshape(3, 1), R=pr.gnss_vel_sigma_m_s**2 * np.eye(3), H=self.H_GNSS_VEL)
        if r_world_from_cam is not None and not self._lock:
            self._r = np.asarray(r_world_from_cam, float)
            self._r_cov = np.radians(5.0) ** 2 * np.eye(3)

    def _pnp_r(self, cov, eps_r_px: float) -> tuple[np.ndarray, np.ndarray | None]:
        pr = self.params
        if cov is None:
            r_pos = pr.pnp_fallback_sigma_m**2 * np.eye(3)
            r_rot = None
        else:
            cov = np.asarray(cov, float)
            if cov.shape == (6, 6):
                r_pos, r_rot = cov[3:, 3:], cov[:3, :3]
            elif cov.shape == (3, 3):
                r_pos, r_rot = cov, None
            else:
                raise ValueError(f"cov must be (6, 6) [rot, pos] or (3, 3) [pos], got {cov.shape}")
        r_pos = r_pos + pr.pnp_floor_m**2 * np.eye(3)
        if r_rot is None:
            r_rot = np.radians(1.0) ** 2 * np.eye(3)
        r_rot = r_rot + pr.pnp_rot_floor_rad**2 * np.eye(3)
        return r_pos, r_rot

    def update_pnp(self, t_s: float, pose: Pose, eps_r_px: float, cov=None) -> PnPDecision:
        """Fuse a PnP pose; `cov` is PnPResult.cov (6, 6: rotation, position) or a (3, 3) position cov."""
        self.predict(t_s)
        pr = self.params
        if not np.isfinite(eps_r_px):
            return PnPDecision(0.0, False, float("nan"), float("nan"), "no PnP pose")
        z = _vec3(pose.position_m, "pose.position_m")
        r_pos, r_rot = self._pnp_r(cov, eps_r_px)
        if not self._initialised:
            self._init_prior(z, r_pos, from_gnss=False)
            self._r, self._r_cov = np.asarray(pose.r_world_from_cam, float), r_rot
            self._lock = True
            return PnPDecision(1.0, True, float("nan"), float("nan"))
        x = self._kf.x.reshape(9)
        y = z - x[:3]
        eps_d = float(np.linalg.norm(y))
        s = self._kf.P[:3, :3] + r_pos
        d2 = float(y @ np.linalg.solve(s, y))
        reason = ""
        if eps_d > pr.th_d_m:
            reason = "eps_d > th_d"
        elif d2 > pr.gate_chi2:
            reason = "mahalanobis gate"
        if reason:
            self._rejects += 1
            if self._rejects >= pr.relock_after:
                # persistent disagreement: our state is wrong, not every measurement -> re-open
                self._kf.P[:3, :3] += (eps_d**2) * np.eye(3)
                self._rejects = 0
            return PnPDecision(0.0, False, eps_d, float("nan"), reason)
        self._rejects = 0
        self._kf.update(z.reshape(3, 1), R=r_pos, H=self.H_PNP)
        # orientation: error-state update on SO(3), world-frame perturbation
        r_meas = np.asarray(pose.r_world_from_cam, float)
        if self._r_cov is None:
            self._r, self._r_cov = r_meas, r_rot
        else:
            k = self._r_cov @ np.linalg.inv(self._r_cov + r_rot)
            self._r = so3_exp(k @ so3_log(r_meas @ self._r.T)) @ self._r
            self._r_cov = (np.eye(3) - k) @ self._r_cov
        self._lock = True
        return PnPDecision(1.0, True, eps_d, float("nan"))

    @property
    def state(self) -> FilterState:
        x = self._kf.x.reshape(9)
        return FilterState(self._t_s if self._t_s is not None else float("nan"), x[:3].copy(), x[3:6].copy(),
                           self._r.copy(), self._kf.P.copy() if self._initialised else None, x[6:].copy(),
                           None if self._r_cov is None else self._r_cov.copy(), self._initialised, self._lock)


def make_filter(kind: str, **kwargs) -> PoseFilter:
    """Filter by config name: "paper" (PaperKalman) or "bias_ekf" (BiasEkf)."""
    if kind == "paper":
        return PaperKalman(PaperKalmanParams(**kwargs))
    if kind in ("bias_ekf", "ekf"):
        return BiasEkf(BiasEkfParams(**kwargs))
    raise ValueError(f"filter = {kind!r}: expected 'paper' or 'bias_ekf'")

"""Camera pose from 2D-3D module correspondences (the paper's EPnP step).

The paper solves the Perspective-n-Point problem with EPnP on the associated module points
(module centres for the CNN detectors, module corners for the edge method), takes the camera
centre as C = -R^T t and judges the estimate by its reprojection error eps_r.

Decisions this module makes where the paper is silent
------------------------------------------------------
* eps_r is the **RMS** reprojection error over all points, in distorted image pixels:
  sqrt(mean_i ||project(X_i) - u_i||^2), the same definition as OpenCV's
  ``solvePnPGeneric(..., reprojectionError)``.
* OpenCV's EPnP has no planar branch: on exactly coplanar points (one bench on flat ground,
  which is what a row flight sees most of the time) it returns poses that are metres off even
  on noise-free data (measured: 16-18 m error on one 26x2 bench seen from 13 m). When the
  world points are (near-)coplanar we therefore also solve with IPPE (OpenCV's planar PnP)
  and keep whichever of the two has the smaller eps_r; `PnPResult.method` says which.
* Near-planar point sets (two benches on slightly different terrain) defeat both EPnP and
  IPPE, so SQPnP (globally optimal for any point configuration) is always solved as well and
  the candidate with the smallest eps_r wins. EPnP remains the first candidate (the paper's
  choice); with exact data all candidates agree to 1e-6 m.
* Degenerate inputs are refused with a reason instead of returning garbage: fewer than
  4 points, collinear world points (all centres of ONE line of modules are collinear: use
  corners, or two or more lines), non-finite values, points behind the camera.
* The pose covariance is first-order: Sigma = s^2 (J^T J)^-1 with J the Jacobian of the
  projected pixels with respect to [world-frame rotation perturbation (rad), camera centre
  (m)] and s the residual standard deviation per pixel coordinate (floored by
  `min_sigma_px`, because a perfect fit does not mean a perfect measurement).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inspector.camera import CameraModel, distort_normalized, project_points
from inspector.types import Pose

#: Smallest / largest singular value of the centred world points below which they are a line.
COLLINEAR_TOL = 1e-3
#: Ratio s3/s1 below which the points are treated as (near-)planar and IPPE is tried as well.
PLANAR_TOL = 0.05


@dataclass(frozen=True, slots=True)
class PnPResult:
    """Outcome of one PnP solve.

    Attributes
    ----------
    pose : T_world_from_cam (camera centre C = -R^T t), None when not ok
    eps_r_px : RMS reprojection error over the points used (the inliers) [px] (inf when not ok)
    n_points : number of 2D-3D correspondences used
    ok : True when a pose was estimated
    reason : "" when ok, else why not ("too few points", "collinear", ...)
    method : solver that produced the pose ("epnp", "ippe", "+lm", "+vvs" suffixes)
    residuals_px : (N,) per-point reprojection error [px] or None (all input points)
    inliers : (N,) bool, the points used for the pose (all True without outlier rejection)
    cov : (6, 6) covariance of [rotation perturbation in world frame (rad), position (m)]
        or None; the rotation perturbation d acts as R = exp([d]x) R_hat
    """

    pose: Pose | None
    eps_r_px: float
    n_points: int
    ok: bool
    reason: str = ""
    method: str = ""
    residuals_px: np.ndarray | None = None
    cov: np.ndarray | None = None
    inliers: np.ndarray | None = None

    @property
    def position_cov_m2(self) -> np.ndarray | None:
        """(3, 3) position block of `cov` [m^2]."""
        return None if self.cov is None else self.cov[3:, 3:]

    @property
    def rotation_cov_rad2(self) -> np.ndarray | None:
        """(3, 3) rotation block of `cov` [rad^2]."""
        return None if self.cov is None else self.cov[:3, :3]


def _fail(n: int, reason: str) -> PnPResult:
    return PnPResult(None, float("inf"), n, False, reason)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix [v]x of a 3-vector."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] -> rotation matrix (Rodrigues)."""
    w = np.asarray(w, float)
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3) + skew(w)
    k = skew(w / th)
    return np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)


def so3_log(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> rotation vector (3,) [rad], angle in [0, pi]."""
    r = np.asarray(r, float)
    c = (np.trace(r) - 1.0) / 2.0
    c = min(1.0, max(-1.0, c))
    th = float(np.arccos(c))
    if th < 1e-7:
        return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if np.pi - th < 1e-4:
        # near pi: axis from the symmetric part
        m = (r + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(m)))
        axis = m[:, i] / np.sqrt(max(m[i, i], 1e-12))
        axis /= np.linalg.norm(axis)
        return th * axis
    return th / (2.0 * np.sin(th)) * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


def reprojection_residuals_px(cam: CameraModel, pose: Pose, image_px: np.ndarray, world_m: np.ndarray) -> np.ndarray:
    """Per-point reprojection error ||project(X_i) - u_i|| [px] (distorted pixels)."""
    px, _ = project_points(cam, pose, world_m)
    return np.linalg.norm(px - image_px, axis=1)


def project_poses_px(cam: CameraModel, r_world_from_cam: np.ndarray, position_m: np.ndarray,
                     pts_world_m: np.ndarray) -> np.ndarray:
    """The same world points (N, 3) seen from K poses ((K, 3, 3) rotations, (K, 3) centres) in one
    batch -> (K, N, 2) distorted pixels (`project_points` for each pose; numerical Jacobians)."""
    pc = np.matmul(pts_world_m[None] - position_m[:, None], r_world_from_cam)  # (K, N, 3) camera axes
    z = pc[..., 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    k, n = pc.shape[:2]
    d = distort_normalized(cam, (pc[..., :2] / zs[..., None]).reshape(-1, 2)).reshape(k, n, 2)
    return np.stack([cam.fx * d[..., 0] + cam.cx, cam.fy * d[..., 1] + cam.cy], axis=2)


def pose_covariance(cam: CameraModel, pose: Pose, world_m: np.ndarray, sigma_px: float) -> np.ndarray | None:
    """First-order covariance (6, 6) of [world rotation perturbation (rad), centre (m)].

    Numerical central-difference Jacobian of the distorted projections; Sigma = sigma^2 (J^T J)^-1.
    Returns None when J^T J is singular (degenerate geometry).
    """
    pts = np.asarray(world_m, float).reshape(-1, 3)
    n = pts.shape[0]
    h_rot, h_pos = 1e-6, 1e-5
    # the 12 perturbed poses (+h, -h per parameter), projected in one batch
    rs, cs, hs = [], [], []
    for k in range(6):
        d = np.zeros(6)
        h = h_rot if k < 3 else h_pos
        d[k] = h
        hs.append(h)
        for sgn in (1.0, -1.0):
            rs.append(so3_exp(sgn * d[:3]) @ pose.r_world_from_cam)
            cs.append(pose.position_m + sgn * d[3:])
    px = project_poses_px(cam, np.array(rs), np.array(cs), pts).reshape(12, 2 * n)
    jac = ((px[0::2] - px[1::2]) / (2 * np.array(hs))[:, None]).T  # (2N, 6)
    jtj = jac.T @ jac
    if np.linalg.cond(jtj) > 1e14:
        return None
    return sigma_px**2 * np.linalg.inv(jtj)


def _solve(flag_name: str, world: np.ndarray, img: np.ndarray, cam: CameraModel):
    import cv2

    try:
        ok, rvec, tvec = cv2.solvePnP(world, img, cam.k, cam.dist_array, flags=getattr(cv2, flag_name))
    except cv2.error:
        return None
    if not ok or rvec is None or np.asarray(rvec).size != 3 or not np.all(np.isfinite(rvec)) or not np.all(np.isfinite(tvec)):
        return None
    return np.asarray(rvec, float).reshape(3, 1), np.asarray(tvec, float).reshape(3, 1)


def estimate_pose(image_px: np.ndarray, world_m: np.ndarray, cam: CameraModel, *, refine: bool | str = False,
                  min_points: int = 4, min_sigma_px: float = 0.5, with_covariance: bool = True,
                  reject_outliers: bool = False, outlier_px: float = 8.0, max_rounds: int = 3) -> PnPResult:
    """EPnP pose of the camera from 2D-3D correspondences.

    Parameters
    ----------
    image_px : (N, 2) observed points in distorted image pixels [px]
    world_m : (N, 3) the same points in the plant model frame (ENU) [m]; module centres
        and/or corners, from one or several benches and rows
    cam : camera intrinsics and distortion
    refine : False, True / "lm" (cv2.solvePnPRefineLM) or "vvs" (cv2.solvePnPRefineVVS):
        optional non-linear refinement of the EPnP result on all points
    min_points : refuse below this many points (EPnP needs 4)
    min_sigma_px : floor of the per-coordinate pixel noise used for the covariance [px]
    with_covariance : compute `cov` (costs 12 projections of the N points)
    reject_outliers : drop points whose residual exceeds max(outlier_px, 3 * 1.4826 * MAD of
        the residuals) and solve again (at most `max_rounds` times). Wrong associations
        (e.g. a module of the neighbouring row) are gross outliers that EPnP does not survive.
    outlier_px : smallest residual treated as an outlier [px]

    Returns
    -------
    PnPResult with the pose T_world_from_cam, the RMS reprojection error eps_r [px], the point
    count and, when not ok, the reason.
    """
    img = np.asarray(image_px, np.float64).reshape(-1, 2)
    world = np.asarray(world_m, np.float64).reshape(-1, 3)
    n = img.shape[0]
    if world.shape[0] != n:
        raise ValueError(f"estimate_pose: {n} image points but {world.shape[0]} world points")
    keep = np.ones(n, bool)
    res = _estimate(img, world, cam, refine, min_points, min_sigma_px, with_covariance and not reject_outliers)
    if reject_outliers:
        for _ in range(max_rounds):
            if not res.ok:
                break
            all_res = reprojection_residuals_px(cam, res.pose, img, world)
            med = float(np.median(all_res[keep]))
            mad = float(np.median(np.abs(all_res[keep] - med)))
            new_keep = all_res <= max(outlier_px, med + 3.0 * 1.4826 * mad)
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
            res = _estimate(img[keep], world[keep], cam, refine, min_points, min_sigma_px, False)
        if res.ok and with_covariance:
            cov = pose_covariance(cam, res.pose, world[keep], max(res.eps_r_px * np.sqrt(res.n_points / max(2 * res.n_points - 6, 1)), min_sigma_px))
            res = PnPResult(res.pose, res.eps_r_px, res.n_points, True, "", res.method, res.residuals_px, cov)
    full_res = None if res.pose is None else reprojection_residuals_px(cam, res.pose, img, world)
    return PnPResult(res.pose, res.eps_r_px, res.n_points, res.ok, res.reason, res.method,
                     full_res if full_res is not None else res.residuals_px, res.cov, keep)


def tilt_error_deg(pose: Pose, up_cam: np.ndarray) -> float:
    """Angle between the world's up direction seen from `pose` and the measured `up_cam` [deg]."""
    est = pose.r_world_from_cam.T @ np.array([0.0, 0.0, 1.0])
    u = np.asarray(up_cam, float) / np.linalg.norm(up_cam)
    return float(np.degrees(np.arccos(np.clip(est @ u, -1.0, 1.0))))


def refine_with_tilt_prior(cam: CameraModel, pose: Pose, image_px: np.ndarray, world_m: np.ndarray,
                           up_cam: np.ndarray, sigma_tilt_deg: float, sigma_px: float,
                           iterations: int = 4) -> Pose:
    """MAP refinement of a PnP pose with the camera's measured tilt as a prior.

    The plant model's rigid error is a yaw, an offset and a height (DESIGN.md): its up axis is the
    true one, so the gravity direction in the camera frame, which the gimbal/IMU attitude measures
    to a fraction of a degree, constrains two of the three rotation angles. Centres of two module
    lines constrain exactly those poorly: PnP trades a camera pitch against a position change of
    the same image (through the lever arm to the row), and a 1 % error in the apparent line
    spacing becomes 0.1 m of range. Yaw (about up) and the position stay the image's business.

    Minimises  sum_i ||project(X_i) - u_i||^2 / sigma_px^2 + ||up_est x up_cam||^2 / sigma_tilt^2
    over [rotation perturbation (world frame, rad), camera centre (m)] by Gauss-Newton with a
    forward-difference Jacobian, starting at `pose`.

    Parameters
    ----------
    cam : camera model (distorted pixels)
    pose : starting T_world_from_cam (the PnP pose)
    image_px, world_m : (N, 2) / (N, 3) the correspondences used by that pose
    up_cam : (3,) measured world-up direction in camera axes, R_world_from_cam_meas^T [0, 0, 1]
    sigma_tilt_deg : standard deviation of the measured tilt [deg], > 0
    sigma_px : standard deviation of an image point [px], > 0
    iterations : most Gauss-Newton steps (from a PnP pose two suffice; it stops once a step is
        below 1e-7 rad and 1e-5 m)

    Returns
    -------
    The refined Pose.
    """
    if not (sigma_tilt_deg > 0 and sigma_px > 0):
        raise ValueError(f"sigma_tilt_deg = {sigma_tilt_deg}, sigma_px = {sigma_px} must be > 0")
    img = np.asarray(image_px, float).reshape(-1, 2)
    world = np.asarray(world_m, float).reshape(-1, 3)
    up = np.asarray(up_cam, float) / np.linalg.norm(up_cam)
    s_tilt = np.radians(sigma_tilt_deg)

    h = 1e-6
    steps = np.vstack([np.zeros(6), h * np.eye(6)])  # the point and its 6 forward differences

    def residuals(x: np.ndarray) -> np.ndarray:
        """(7, 2N + 3) residuals at x and at x + h e_k, projected in one batch."""
        rs = np.stack([so3_exp(x[:3] + d[:3]) @ pose.r_world_from_cam for d in steps])  # (7, 3, 3)
        cs = pose.position_m + x[3:] + steps[:, 3:]  # (7, 3)
        px = project_poses_px(cam, rs, cs, world)
        tilt = np.cross(rs[:, 2, :], up) / s_tilt  # R^T e_z is the third row of R
        return np.concatenate([((px - img) / sigma_px).reshape(7, -1), tilt], axis=1)

    x = np.zeros(6)
    for _ in range(iterations):
        r = residuals(x)
        jac = ((r[1:] - r[0]) / h).T
        step = np.linalg.lstsq(jac, -r[0], rcond=None)[0]
        x = x + step
        if np.linalg.norm(step[:3]) < 1e-7 and np.linalg.norm(step[3:]) < 1e-5:
            break
    return Pose(so3_exp(x[:3]) @ pose.r_world_from_cam, pose.position_m + x[3:])


def rect_centre_offsets_px(cam: CameraModel, pose: Pose, corners_m: np.ndarray) -> np.ndarray:
    """Offset of a module's minimum-area-rectangle centre from the image of its centre [px].

    A CNN detector reports a module at the centre of the minimum-area rectangle of its mask. Seen
    obliquely, a module images as a trapezoid whose far side is shorter, and that rectangle's
    centre lies towards the near side of where the module centre projects (the diagonals'
    intersection, projectively exact): on the PPA1 replica 0.9 px for the far modules to 5 px for
    the near ones (12 m, camera pitch ~-35 deg). The gradient reads to PnP as a scale error, i.e.
    a range error of 0.1-0.15 m. Given a pose close to the truth (a first PnP), this returns what
    to subtract from the detected centres.

    Parameters
    ----------
    cam : camera model (distorted pixels, as the detections)
    pose : T_world_from_cam to project with
    corners_m : (N, 4, 3) the modules' corners in the plant frame [m]

    Returns
    -------
    (N, 2) min-area-rectangle centre of the projected corners minus the projected module centre
    (the corners' mean in 3D) [px]; zeros for a module not in front of the camera.
    """
    import cv2

    c = np.asarray(corners_m, float).reshape(-1, 4, 3)
    n = c.shape[0]
    uv, depth = project_points(cam, pose, np.concatenate([c.reshape(-1, 3), c.mean(axis=1)]))
    quads, centre = uv[:4 * n].reshape(n, 4, 2), uv[4 * n:]
    ok = (depth[:4 * n].reshape(n, 4) > 0).all(axis=1) & (depth[4 * n:] > 0)
    out = np.zeros((n, 2))
    for i in np.flatnonzero(ok):
        out[i] = np.asarray(cv2.minAreaRect(quads[i].astype(np.float32))[0], float) - centre[i]
    return out


def _estimate(img: np.ndarray, world: np.ndarray, cam: CameraModel, refine, min_points: int, min_sigma_px: float,
              with_covariance: bool) -> PnPResult:
    import cv2

    n = img.shape[0]
    if n < max(4, min_points):
        return _fail(n, f"too few points ({n} < {max(4, min_points)})")
    if not (np.all(np.isfinite(img)) and np.all(np.isfinite(world))):
        return _fail(n, "non-finite coordinates")
    s = np.linalg.svd(world - world.mean(axis=0), compute_uv=False)
    if s[0] < 1e-9 or s[1] / s[0] < COLLINEAR_TOL:
        return _fail(n, "collinear world points (one line of module centres: use corners or 2+ lines)")
    candidates: list[tuple[str, np.ndarray, np.ndarray]] = []
    sol = _solve("SOLVEPNP_EPNP", world, img, cam)
    if sol is not None:
        candidates.append(("epnp", *sol))
    if s[2] / s[0] < PLANAR_TOL:
        sol = _solve("SOLVEPNP_IPPE", world, img, cam)
        if sol is not None:
            candidates.append(("ippe", *sol))
    # Nearly-but-not-exactly coplanar points (two benches on slightly different terrain) break
    # both: EPnP is ill-conditioned and IPPE assumes an exact plane (measured on PPA2 replicas:
    # 100-200 px eps_r where SQPnP gives 2.8 px on the same points). SQPnP is globally optimal
    # for any configuration and costs ~0.1 ms, so it is always a candidate.
    sol = _solve("SOLVEPNP_SQPNP", world, img, cam)
    if sol is not None:
        candidates.append(("sqpnp", *sol))
    if not candidates:
        return _fail(n, "solver failed")
    best = None
    for method, rvec, tvec in candidates:
        if refine:
            kind = "vvs" if refine == "vvs" else "lm"
            rvec, tvec = rvec.copy(), tvec.copy()
            try:
                if kind == "vvs":
                    rvec, tvec = cv2.solvePnPRefineVVS(world, img, cam.k, cam.dist_array, rvec, tvec)
                else:
                    rvec, tvec = cv2.solvePnPRefineLM(world, img, cam.k, cam.dist_array, rvec, tvec)
            except cv2.error:
                pass
            method = f"{method}+{kind}"
        pose = Pose.from_opencv(rvec, tvec)
        res = reprojection_residuals_px(cam, pose, img, world)
        eps = float(np.sqrt(np.mean(res**2)))
        if not np.isfinite(eps):
            continue
        # Candidates are in order of preference (EPnP first, the paper's solver): a later one
        # replaces the current best only when clearly better, not on a numerical tie.
        if best is None or eps < best[1] - max(1e-3, 0.05 * best[1]):
            best = (pose, eps, res, method)
    if best is None:
        return _fail(n, "solver produced no finite pose")
    pose, eps, res, method = best
    depth = (world - pose.position_m) @ pose.r_world_from_cam[:, 2]
    if np.any(depth <= 0):
        return PnPResult(None, eps, n, False, f"{int(np.sum(depth <= 0))} points behind the camera", method, res)
    cov = None
    if with_covariance:
        dof = max(2 * n - 6, 1)
        sigma = max(float(np.sqrt(np.sum(res**2) / dof)), min_sigma_px)
        cov = pose_covariance(cam, pose, world, sigma)
    return PnPResult(pose, eps, n, True, "", method, res, cov)

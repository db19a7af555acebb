"""Edge-based semantic structure detection: the paper's training-free method (appendix B).

Pipeline per frame (each stage timed, ``Detections.timings_ms``):

1. ``rectify``: BGR -> gray, area-downscale to a maximum dimension of 800 px, undistort with
   the camera model (one cached ``cv2.remap``); the working image has the pinhole camera
   ``cam.scaled(w, h)`` without distortion, so module edges are straight lines.
2. ``blur``: contrast stretch (2nd..98th percentile -> 0..255, so light and dark module types
   reach Canny with the same contrast) and a Gaussian blur whose kernel adapts over time
   (:class:`AdaptiveBlur`) so the focus measure (:func:`focus_measure`) meets the target.
3. ``canny``/``hough``: Canny edges from the Sobel derivatives; edge pixels are split by their
   gradient direction into the long (along-row, near the dominant direction) and the short
   (across-row) family, and each family gets its own Hough transform and its own weight
   (vote) threshold: long lines collect votes along the whole row, short ones only across
   the bench height.
4. ``cluster``: hierarchical clustering of each family with the Hausdorff line distance
   (:func:`inspector.vision.edge_graph.hausdorff_line_distance`), cut at a distance threshold,
   cluster = vector mean line.
5. ``sphere``: lines -> great circles through ``K^-1``; vanishing direction of the long family
   (consensus), then the short family's vanishing direction constrained perpendicular to it;
   lines without perpendicular support are discarded.
6. ``graph``: G(V, E) with vertices at the intersections and edges between consecutive
   vertices supported by edge pixels; modules are its 4-vertex simple cycles that pass the
   size and aspect filters; logical (line, column) coordinates from their adjacency.
7. ``preseg`` (optional): a mask callable (e.g. the pre-segmentation U-Net at 400x225); keep
   the largest segment and the segments near its middle axis, drop edges outside.
8. Output: :class:`inspector.types.Detections` with corners in distorted full-resolution
   pixels (TL, TR, BR, BL), plus :class:`EdgeResult` with the vertices and their logical
   coordinates (:meth:`EdgeDetector.analyze`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from inspector.camera import CameraModel, distort_normalized, h20t_wide_1080p
from inspector.errors import ConfigError, DetectorInputError
from inspector.types import Detections, ModuleDetection
from inspector.vision import edge_graph as eg

MaskFn = Callable[[np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True, slots=True)
class EdgeParams:
    """Parameters of the edge method (pixels are working-image pixels unless named _full).

    max_dim_px : working image maximum dimension (paper: 800) [px]
    focus_target : target of :func:`focus_measure` (var of Laplacian / var of intensity) [px^-4]
    blur_kernel_min_px, blur_kernel_max_px : odd Gaussian kernel bounds [px]
    stretch_percentiles : contrast stretch input range [%]
    canny_low, canny_high : Canny hysteresis thresholds on the L2 Sobel (3x3) gradient of the
        stretched image [intensity/px x 8]
    canny_high_rel : if set, the thresholds grow with the frame's gradients (see
        :func:`canny_with_gradients`): the fixed ones are then the minimum
    row_angle_deg, row_angle_tol_deg : prior image direction of the rows and how far the
        dominant long direction may be from it [deg]
    long_band_deg : edge pixels whose gradient is within this of the dominant long-edge
        normal belong to the long family [deg]
    hough_theta_deg, short_theta_deg : Hough angle resolution of the long and the short family
        [deg] (rho resolution 1 px)
    long_weight_min, short_weight_min : weight thresholds of the long family (standard Hough
        votes [edge px]) and the short family (probabilistic Hough segment length [px])
    short_max_gap_px : largest gap bridged inside one short segment [px]
    min_component_px, clutter_frac_min : when at least clutter_frac_min of the short family's
        edge pixels lie in 8-connected components smaller than min_component_px (bounding-box
        diagonal), those components are dropped before its Hough transform (ground texture,
        :func:`drop_small_components`) [px], [-]; min_component_px 0 disables
    mask_long_weight_min : the long family's threshold when a pre-segmentation mask is used
        (None: long_weight_min): the mask removes the clutter that the higher threshold is
        for, and a short visible bench (the bench end) has long edges of ~100 px [edge px]
    max_lines_per_family : strongest Hough lines kept per family before clustering
    refine_band_px : each Hough line is refitted (TLS) to the edge pixels within this [px]
    cluster_distance_px : Hausdorff distance at which clustering stops [px]
    segment_gap_px : short segments further apart than this along their direction are never
        clustered together (column edges of different rows) [px]
    long_run_gap_px : long lines are split where their edge support has a gap longer than
        this (bench gaps, non-collinear benches) and each run is refitted alone [px] (0: off)
    extent_margin_px : a vertex must lie within this of its lines' segments [px] (< 0:
        no limit)
    min_vertex_separation_px : of two vertices closer than this on one long line only the
        one on the heavier short line is kept [px]
    vp_tol_deg : a line belongs to a vanishing direction when its great circle passes within
        this angle [deg]
    perp_tol_deg : maximum angle between the unconstrained short vanishing direction and the
        great circle perpendicular to the long one [deg]
    support_near_px, support_min : an edge of G(V,E) needs `support_min` of its samples within
        `support_near_px` of an edge pixel
    family_support : graph edges along long (short) lines are supported only by the long
        (short) family's edge pixels (gradient direction and frame-band filtered), not by any
        Canny pixel: lines through ground texture find little support
    aspect_range : accepted module height / width in the working image when module_size_m is
        None [-]
    aspect_tolerance : with module_size_m, the accepted height / width is the module's own
        ratio divided or multiplied by at most this (perspective foreshortening) [-]
    side_range_px : accepted module side lengths [px]
    neighbour_ratio_max : a module's width (height) may differ from the median of its line
        (column) by at most this factor [-]
    mask_axis_dist : other mask segments are kept when their centroid is within this many
        half-thicknesses of the largest segment's middle axis [-]
    mask_dilate_px : growth of the pre-segmentation mask before masking edges [px]
    ridge_kernel_px, ridge_rel, ridge_reach_px : frame-band evidence (:func:`frame_ridge_masks`):
        1D top-hat length [px] (1 disables), relative threshold [-], mask growth [px]
    ridge_polarity : "bright" (RGB: the aluminium frames are thin bright bands, white top-hat)
        or "dark" (thermal, white-hot palette: frames and gaps are cooler, thin dark bands,
        black top-hat)
    module_size_m : (width along the row, height along the slope) of a module [m], or None to
        output the raw graph cells; with it, each cell is mapped to the module's own corners:
        a side shared with a neighbour lies on the centre of the dark gap (moved inward by
        module_gap_m / 2), an outer side on the centre of the bright frame band that Canny sees
        on both flanks (moved outward by frame_width_m / 2); the shift is projective (the cell
        homography), so it is exact for a planar module
    frame_width_m, module_gap_m : aluminium frame width and gap between modules [m]
    outer_frame_frac : where an outer (unshared) cell side lies inside the module, in frame
        widths from the module edge: 0.5 = the frame centre (RGB: Canny sees both flanks of
        the bright frame), 1.0 = the frame's inner edge (thermal: the warm cells against the
        cool frame are the only strong step; the frame-to-ground step is weak) [-]
    """

    max_dim_px: int = 800
    focus_target: float = 0.35
    blur_kernel_min_px: int = 1
    blur_kernel_max_px: int = 9
    stretch_percentiles: tuple[float, float] = (2.0, 98.0)
    canny_low: float = 120.0
    canny_high: float = 300.0
    canny_high_rel: float | None = None
    row_angle_deg: float = 0.0
    row_angle_tol_deg: float = 40.0
    long_band_deg: float = 25.0
    hough_theta_deg: float = 0.5
    short_theta_deg: float = 1.0
    short_max_gap_px: float = 3.0
    min_component_px: float = 10.0
    clutter_frac_min: float = 0.3
    long_weight_min: int = 120
    mask_long_weight_min: int | None = 60
    short_weight_min: int = 25
    max_lines_per_family: int = 250
    refine_band_px: float = 5.0
    refine_iterations: int = 2
    segment_gap_px: float = 60.0
    long_run_gap_px: float = 15.0
    min_vertex_separation_px: float = 3.0
    extent_margin_px: float = 8.0
    cluster_distance_px: float = 6.0
    vp_tol_deg: float = 2.5
    perp_tol_deg: float = 3.0
    support_near_px: float = 3.0
    family_support: bool = False
    support_min: float = 0.6
    aspect_range: tuple[float, float] = (0.2, 5.0)
    aspect_tolerance: float = 1.6
    side_range_px: tuple[float, float] = (6.0, 400.0)
    neighbour_ratio_max: float = 1.45
    mask_axis_dist: float = 2.0
    mask_dilate_px: int = 4
    ridge_kernel_px: int = 7
    ridge_rel: float = 0.35
    ridge_reach_px: int = 2
    ridge_polarity: str = "bright"
    module_size_m: tuple[float, float] | None = (0.992, 1.956)
    frame_width_m: float = 0.035
    module_gap_m: float = 0.02
    outer_frame_frac: float = 0.5

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise ConfigError(f"edge.{name} = {getattr(self, name)!r}: {why}")

        if not 64 <= self.max_dim_px <= 4096:
            bad("max_dim_px", "must be in [64, 4096]")
        for name in ("blur_kernel_min_px", "blur_kernel_max_px"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0:
                bad(name, "must be an odd kernel size >= 1")
        if self.blur_kernel_max_px < self.blur_kernel_min_px:
            bad("blur_kernel_max_px", "must be >= blur_kernel_min_px")
        if not self.focus_target > 0:
            bad("focus_target", "must be > 0")
        if not 0 < self.canny_low <= self.canny_high:
            bad("canny_low", "must satisfy 0 < canny_low <= canny_high")
        if not 0 <= self.stretch_percentiles[0] < self.stretch_percentiles[1] <= 100:
            bad("stretch_percentiles", "must be 0 <= lo < hi <= 100")
        if not 0 < self.long_band_deg < 90:
            bad("long_band_deg", "must be in (0, 90)")
        if self.min_component_px < 0 or not 0 <= self.clutter_frac_min <= 1:
            bad("min_component_px", "min_component_px must be >= 0 and clutter_frac_min in [0, 1]")
        if self.mask_long_weight_min is not None and self.mask_long_weight_min < 1:
            bad("mask_long_weight_min", "must be >= 1 or None")
        if self.long_weight_min < 1 or self.short_weight_min < 1:
            bad("short_weight_min", "vote thresholds must be >= 1")
        if not self.cluster_distance_px > 0:
            bad("cluster_distance_px", "must be > 0")
        if not 0 < self.support_min <= 1:
            bad("support_min", "must be in (0, 1]")
        if not 0 < self.aspect_range[0] < self.aspect_range[1]:
            bad("aspect_range", "must be 0 < min < max")
        if not 0 < self.side_range_px[0] < self.side_range_px[1]:
            bad("side_range_px", "must be 0 < min < max")
        if not self.neighbour_ratio_max > 1:
            bad("neighbour_ratio_max", "must be > 1")
        if self.module_size_m is not None and not (len(self.module_size_m) == 2 and min(self.module_size_m) > 0):
            bad("module_size_m", "must be (width_m, height_m) > 0 or None")
        if self.frame_width_m < 0 or self.module_gap_m < 0:
            bad("frame_width_m", "frame width and module gap must be >= 0")
        if self.ridge_polarity not in ("bright", "dark"):
            bad("ridge_polarity", 'must be "bright" or "dark"')
        if not 0 <= self.outer_frame_frac <= 2:
            bad("outer_frame_frac", "must be in [0, 2] frame widths")

    @classmethod
    def preset(cls, name: str, **overrides) -> "EdgeParams":
        """A named parameter set (:data:`EDGE_PRESETS`: "rgb", "thermal") with overrides."""
        if name not in EDGE_PRESETS:
            raise ConfigError(f"edge preset {name!r}: unknown (known: {sorted(EDGE_PRESETS)})")
        unknown = set(overrides) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"edge: unknown parameter(s) {sorted(unknown)}")
        return cls(**{**EDGE_PRESETS[name], **overrides})


# Named parameter sets. "thermal": 8-bit white-hot view of the 640x512 radiometric camera
# (modules warm and bright, frames and gaps cool and dark); measured in docs/edge_method.md.
EDGE_PRESETS: dict[str, dict] = {
    "rgb": {},
    "thermal": {"ridge_kernel_px": 1, "ridge_polarity": "dark", "outer_frame_frac": 1.0, "long_weight_min": 30},
}


# --------------------------------------------------------------------------- 1. rectify
@dataclass(frozen=True, slots=True)
class Rectification:
    """Cached maps from the working (undistorted, scaled) image to the input image.

    cam_in : camera of the input image; cam_work : distortion-free camera of the working image
    pyramid_levels : the input is first halved this many times (cv2.pyrDown, anti-aliased)
    map1, map2 : cv2.remap maps (fixed point) working px -> pyramid-level distorted px
    map_x, map_y : float maps working px -> full input px (for masks of any size)
    """

    cam_in: CameraModel
    cam_work: CameraModel
    pyramid_levels: int
    map1: np.ndarray
    map2: np.ndarray
    map_x: np.ndarray
    map_y: np.ndarray

    @property
    def work_size(self) -> tuple[int, int]:
        return self.cam_work.width, self.cam_work.height


def working_size(width: int, height: int, max_dim_px: int) -> tuple[int, int]:
    """Size of the working image: the input scaled so its larger side is max_dim_px (never up)."""
    s = min(1.0, max_dim_px / max(width, height))
    return max(int(round(width * s)), 16), max(int(round(height * s)), 16)


def make_rectification(cam: CameraModel, width: int, height: int, max_dim_px: int) -> Rectification:
    """Undistort-and-scale maps for an input of width x height (camera scaled if it differs)."""
    cam_in = cam if (cam.width, cam.height) == (width, height) else cam.scaled(width, height)
    ww, wh = working_size(width, height, max_dim_px)
    levels, pw, ph = 0, width, height
    while (pw + 1) // 2 >= ww and (ph + 1) // 2 >= wh:  # halve while still >= the working size
        pw, ph, levels = (pw + 1) // 2, (ph + 1) // 2, levels + 1
    f = 2.0 ** levels  # cv2.pyrDown: output pixel i is centred on input pixel 2 i
    cam_pyr = CameraModel(pw, ph, cam_in.fx / f, cam_in.fy / f, cam_in.cx / f, cam_in.cy / f, cam_in.dist)
    sw = cam_in.scaled(ww, wh)
    cam_work = CameraModel(ww, wh, sw.fx, sw.fy, sw.cx, sw.cy)
    mx, my = cv2.initUndistortRectifyMap(cam_pyr.k, cam_pyr.dist_array, None, cam_work.k, (ww, wh), cv2.CV_32FC1)
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    # the float maps are kept in full-input pixels, for masks of any size
    return Rectification(cam_in, cam_work, levels, m1, m2, mx * f, my * f)


def rectify_gray(image_bgr: np.ndarray, rect: Rectification) -> np.ndarray:
    """BGR input -> undistorted gray working image (uint8)."""
    ww, wh = rect.work_size
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    for _ in range(rect.pyramid_levels):
        gray = cv2.pyrDown(gray)
    return cv2.remap(gray, rect.map1, rect.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def work_to_distorted_px(rect: Rectification, pts_work_px: np.ndarray) -> np.ndarray:
    """Working (undistorted) pixels (N, 2) -> distorted pixels of the full input image (N, 2)."""
    p = np.asarray(pts_work_px, float).reshape(-1, 2)
    cw, ci = rect.cam_work, rect.cam_in
    xy = np.column_stack([(p[:, 0] - cw.cx) / cw.fx, (p[:, 1] - cw.cy) / cw.fy])
    d = distort_normalized(ci, xy)
    return np.column_stack([ci.fx * d[:, 0] + ci.cx, ci.fy * d[:, 1] + ci.cy])


# --------------------------------------------------------------------------- 2. blur
def stretch_contrast(gray: np.ndarray, percentiles: tuple[float, float] = (2.0, 98.0)) -> np.ndarray:
    """Linear stretch so the given intensity percentiles map to 0 and 255 (uint8 -> uint8)."""
    sample = gray[::4, ::4]
    lo, hi = np.percentile(sample, percentiles)
    if hi - lo < 1.0:
        return gray.copy()
    alpha = 255.0 / (hi - lo)
    return cv2.convertScaleAbs(gray, alpha=alpha, beta=-lo * alpha)


def focus_measure(gray: np.ndarray) -> float:
    """Normalised focus measure F = var(Laplacian(I)) / var(I) [px^-4].

    The paper adapts the blur to "the variance of the intensity"; the raw intensity variance
    is dominated by the large dark/bright areas and barely changes with a few pixels of blur,
    so we normalise the variance of the 3x3 Laplacian (the classic focus measure, which falls
    monotonically with blur) by the intensity variance. F is invariant to contrast and
    brightness (same F for light and dark module types at equal sharpness) and falls
    monotonically as the Gaussian kernel grows.
    """
    _, sd = cv2.meanStdDev(gray)
    v = float(sd[0, 0]) ** 2
    if v < 1e-6:
        return 0.0
    _, sd_lap = cv2.meanStdDev(cv2.Laplacian(gray, cv2.CV_16S, ksize=1))
    return float(sd_lap[0, 0]) ** 2 / v


class AdaptiveBlur:
    """Gaussian blur whose kernel adapts over frames so the focus measure meets a target.

    Each call starts from the previous frame's kernel and increases it (by 2 px, odd sizes)
    until ``focus_measure(blurred) <= target`` or the maximum kernel is reached (the paper's
    rule). When the previous kernel already over-smooths (the next smaller kernel also meets
    the target), it shrinks by one step per frame, so the kernel follows the scene slowly.
    """

    def __init__(self, focus_target: float, kernel_min_px: int = 1, kernel_max_px: int = 9) -> None:
        if not focus_target > 0:
            raise ConfigError(f"focus_target = {focus_target!r} must be > 0")
        if kernel_min_px < 1 or kernel_min_px % 2 == 0 or kernel_max_px < kernel_min_px or kernel_max_px % 2 == 0:
            raise ConfigError(f"blur kernel range [{kernel_min_px}, {kernel_max_px}] must be odd sizes, min <= max")
        self.focus_target = float(focus_target)
        self.kernel_min_px = int(kernel_min_px)
        self.kernel_max_px = int(kernel_max_px)
        self.kernel_px = int(kernel_min_px)
        self.focus = float("nan")

    @staticmethod
    def blur(gray: np.ndarray, kernel_px: int) -> np.ndarray:
        return gray if kernel_px <= 1 else cv2.GaussianBlur(gray, (kernel_px, kernel_px), 0)

    def apply(self, gray: np.ndarray) -> np.ndarray:
        """Blur one frame; updates ``kernel_px`` and ``focus`` (of the returned image)."""
        k = self.kernel_px
        if k > self.kernel_min_px:  # try one step smaller first
            smaller = self.blur(gray, k - 2)
            f = focus_measure(smaller)
            if f <= self.focus_target:
                self.kernel_px, self.focus = k - 2, f
                return smaller
        out = self.blur(gray, k)
        f = focus_measure(out)
        while f > self.focus_target and k < self.kernel_max_px:
            k += 2
            out = self.blur(gray, k)
            f = focus_measure(out)
        self.kernel_px, self.focus = k, f
        return out


# --------------------------------------------------------------------------- 3. edges, lines
def canny_with_gradients(gray: np.ndarray, low: float, high: float, high_rel: float | None = None,
                         percentile: float = 99.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Canny edges (L2 gradient) and the Sobel derivatives it used (int16).

    With ``high_rel``, the thresholds adapt to the frame: ``high = max(high, high_rel *
    P(|grad|))`` with P the given percentile of the gradient magnitude (the module frames are
    the strongest edges of a PV scene) and ``low = high * low / high`` (same hysteresis ratio).
    """
    dx = cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3)
    dy = cv2.Sobel(gray, cv2.CV_16S, 0, 1, ksize=3)
    if high_rel is not None:
        sx = dx[::3, ::3].astype(np.float32)
        sy = dy[::3, ::3].astype(np.float32)
        level = float(np.percentile(np.hypot(sx, sy), percentile)) * high_rel
        if level > high:
            low, high = low * level / high, level
    edges = cv2.Canny(dx, dy, low, high, L2gradient=True)
    return edges, dx, dy


def edge_directions(edges: np.ndarray, dx: np.ndarray, dy: np.ndarray):
    """Edge pixel coordinates and their gradient direction in [0, pi) and magnitude."""
    pts = cv2.findNonZero(edges)  # same row-major order as np.nonzero, several times faster
    pts = np.zeros((0, 2), np.int64) if pts is None else pts.reshape(-1, 2)
    u, v = pts[:, 0], pts[:, 1]
    gx = dx[v, u].astype(np.float32)
    gy = dy[v, u].astype(np.float32)
    return v, u, np.mod(np.arctan2(gy, gx), np.pi), np.hypot(gx, gy)


def dominant_normal_angle(ang: np.ndarray, mag: np.ndarray, prior_rad: float, tol_rad: float) -> float:
    """Gradient direction (in [0, pi)) of the strongest edge family near the prior [rad].

    ``prior_rad`` is the prior image direction of the rows; their edge normals are at
    prior + pi/2. The magnitude-weighted histogram of gradient directions ``ang`` at edge pixels
    (1 deg bins, smoothed) is searched within ``tol_rad`` of that normal.
    """
    normal = (prior_rad + np.pi / 2) % np.pi
    if len(ang) == 0:
        return normal
    bins = np.minimum((ang * (180.0 / np.pi)).astype(np.int64), 179)
    hist = np.bincount(bins, weights=mag, minlength=180).astype(float)
    hist = np.convolve(np.concatenate([hist[-3:], hist, hist[:3]]), np.ones(5) / 5, mode="same")[3:-3]
    centers = (np.arange(180) + 0.5) * np.pi / 180
    diff = np.abs((centers - normal + np.pi / 2) % np.pi - np.pi / 2)
    hist[diff > tol_rad] = -1.0
    return float(centers[int(np.argmax(hist))])


def split_edges(shape: tuple[int, int], v: np.ndarray, u: np.ndarray, ang: np.ndarray, normal_rad: float,
                band_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Edge pixels -> (long, short) maps by the gradient direction's distance to normal_rad."""
    is_long = np.abs(np.mod(ang - normal_rad + np.pi / 2, np.pi) - np.pi / 2) < band_rad
    long_map = np.zeros(shape, np.uint8)
    short_map = np.zeros(shape, np.uint8)
    flat = v.astype(np.int64) * shape[1] + u
    long_map.reshape(-1)[flat[is_long]] = 255
    short_map.reshape(-1)[flat[~is_long]] = 255
    return long_map, short_map


def percentile_u8(img: np.ndarray, q: float) -> float:
    """``np.percentile(img, q)`` (linear interpolation) of a uint8 image from its histogram."""
    hist = np.bincount(np.ascontiguousarray(img).ravel(), minlength=256)
    n = int(hist.sum())
    if n == 0:
        return 0.0
    pos = q / 100.0 * (n - 1)
    k = int(np.floor(pos))
    cum = np.cumsum(hist)
    lo = int(np.searchsorted(cum, k + 1))  # value of the k-th (0-based) order statistic
    hi = int(np.searchsorted(cum, min(k + 2, n)))
    return lo + (pos - k) * (hi - lo)


def frame_ridge_masks(gray: np.ndarray, normal_rad: float, kernel_px: int, rel: float,
                      reach_px: int, polarity: str = "bright") -> tuple[np.ndarray, np.ndarray]:
    """Where the image has thin bright bands: module frames (and frame-gap-frame bands).

    A white top-hat with a 1D kernel across each family (vertical kernel for the near-
    horizontal long family, horizontal for the short one) responds to bright structures
    narrower than the kernel and not to steps (cell-to-cell shading) or wide areas. The
    threshold is relative (``rel`` x the 99.5th percentile of the response), so light and dark
    module types are treated alike. The masks are grown by ``reach_px`` to cover the two Canny
    flanks of a band. With ``polarity="dark"`` the black top-hat finds thin dark bands instead
    (thermal frames and gaps).

    Returns
    -------
    (long_mask, short_mask) uint8 0/255
    """
    horizontal_rows = abs(np.cos(normal_rad)) < np.sqrt(0.5)  # long edges nearer horizontal
    k_across_long = (1, kernel_px) if horizontal_rows else (kernel_px, 1)
    k_across_short = (kernel_px, 1) if horizontal_rows else (1, kernel_px)
    out = []
    for ks in (k_across_long, k_across_short):
        op = cv2.MORPH_TOPHAT if polarity == "bright" else cv2.MORPH_BLACKHAT
        th = cv2.morphologyEx(gray, op, cv2.getStructuringElement(cv2.MORPH_RECT, ks))
        level = max(percentile_u8(th[::2, ::2], 99.5) * rel, 8.0)
        m = np.where(th > level, np.uint8(255), np.uint8(0))
        if reach_px > 0:
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_RECT, (2 * reach_px + 1, 2 * reach_px + 1)))
        out.append(m)
    return out[0], out[1]


def frame_ridge_filter(gray, long_map, short_map, normal_rad, kernel_px, rel, reach_px, polarity="bright"):
    """Keep only the edge pixels next to thin frame bands (see frame_ridge_masks)."""
    lm, sm = frame_ridge_masks(gray, normal_rad, kernel_px, rel, reach_px, polarity)
    return cv2.bitwise_and(long_map, lm), cv2.bitwise_and(short_map, sm)


def drop_small_components(edge_map: np.ndarray, min_extent_px: float, clutter_frac_min: float = 0.0) -> np.ndarray:
    """Remove 8-connected edge components whose bounding box diagonal is < min_extent_px,
    when they hold at least ``clutter_frac_min`` of the edge pixels (a cluttered map).

    Ground texture (gravel, grass) leaves short squiggles of every direction; the
    probabilistic Hough transform clears the pixels of every line it walks, also of the
    spurious ones the texture votes for, and so loses real column edges in clutter. Module
    edges are long connected chains and stay. In a sparse map the small components are
    mostly fragments of real (far, short) column edges and are kept.
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(edge_map, connectivity=8)
    if n <= 1:
        return edge_map
    diag2 = stats[:, cv2.CC_STAT_WIDTH].astype(np.int64) ** 2 + stats[:, cv2.CC_STAT_HEIGHT].astype(np.int64) ** 2
    big = diag2 >= min_extent_px ** 2
    area = stats[1:, cv2.CC_STAT_AREA]
    if area[~big[1:]].sum() < clutter_frac_min * max(area.sum(), 1):
        return edge_map
    keep = big.astype(np.uint8) * 255
    keep[0] = 0
    return keep[labels]


def hough_lines(edge_map: np.ndarray, threshold: int, theta_res_rad: float, max_lines: int,
                theta_range: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Standard Hough transform with votes -> (lines (N, 3) normalised, votes (N,)).

    OpenCV 5 ``HoughLinesWithAccumulator`` returns rows (rho, theta, votes); shapes (N, 3) and
    (N, 1, 3) are both accepted. Only the ``max_lines`` strongest are kept.
    """
    kw = {}
    if theta_range is not None:
        kw = {"min_theta": max(0.0, theta_range[0]), "max_theta": min(np.pi, theta_range[1])}
    out = cv2.HoughLinesWithAccumulator(edge_map, 1.0, theta_res_rad, int(threshold), **kw)
    if out is None or len(out) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    rtv = np.asarray(out, float).reshape(-1, 3)
    rtv = rtv[np.argsort(-rtv[:, 2])[:max_lines]]
    return eg.lines_from_hough(rtv[:, :2]), rtv[:, 2]


def hough_segments(edge_map: np.ndarray, min_length_px: float, theta_res_rad: float, max_gap_px: float,
                   max_lines: int) -> tuple[np.ndarray, np.ndarray]:
    """Probabilistic Hough segments -> lines (N, 3) through the endpoints, weights = length [px],
    and the segment endpoints (N, 2, 2).

    Used for the short family: a column edge spans only the bench height, and the standard
    transform would also sum texture edge pixels along the whole image height. OpenCV 5
    ``HoughLinesP`` returns (N, 4); (N, 1, 4) is accepted too.
    """
    out = cv2.HoughLinesP(edge_map, 1.0, theta_res_rad, max(int(min_length_px * 0.5), 1),
                          minLineLength=float(min_length_px), maxLineGap=float(max_gap_px))
    if out is None or len(out) == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2, 2))
    seg = np.asarray(out, float).reshape(-1, 4)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    order = np.argsort(-length)[:max_lines]
    seg, length = seg[order], length[order]
    ok = length > 0
    lines = np.cross(np.column_stack([seg[ok, :2], np.ones(ok.sum())]), np.column_stack([seg[ok, 2:], np.ones(ok.sum())]))
    return eg.normalize_lines(lines), length[ok], seg[ok].reshape(-1, 2, 2)


# --------------------------------------------------------------------------- 7. pre-seg
def presegmentation_keep(mask: np.ndarray, axis_dist: float = 2.0) -> np.ndarray:
    """Keep the largest segment of a binary mask and the segments near its middle axis.

    The middle axis is the principal axis of the largest segment (through its centroid); its
    half-thickness is area / (2 * length along the axis). Another segment is kept when its
    centroid lies within ``axis_dist`` half-thicknesses of the axis (e.g. the next bench of
    the same row behind a bench gap), so neighbouring rows (parallel, offset) are dropped.

    Returns
    -------
    uint8 mask (0/255) of the same size
    """
    m = (np.asarray(mask) > 0).astype(np.uint8)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros_like(m)
    areas = stats[1:, cv2.CC_STAT_AREA]
    big = 1 + int(np.argmax(areas))
    ys, xs = np.nonzero(labels == big)
    pts = np.column_stack([xs, ys]).astype(float)
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    d = vt[0]
    along = (pts - c) @ d
    length = max(float(along.max() - along.min()), 1.0)
    half_thick = max(len(pts) / (2.0 * length), 1.0)
    normal = np.array([-d[1], d[0]])
    keep = np.zeros(n, bool)
    keep[big] = True
    for k in range(1, n):
        if k != big and abs(float((cents[k] - c) @ normal)) <= axis_dist * half_thick:
            keep[k] = True
    return np.where(keep[labels], np.uint8(255), np.uint8(0))


def mask_to_work(mask: np.ndarray, rect: Rectification, dilate_px: int) -> np.ndarray:
    """A mask of the distorted input at any size -> working (rectified) image mask (0/255)."""
    mh, mw = mask.shape
    sx, sy = mw / rect.cam_in.width, mh / rect.cam_in.height
    mx = (rect.map_x + 0.5) * sx - 0.5
    my = (rect.map_y + 0.5) * sy - 0.5
    out = cv2.remap(mask, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if dilate_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        out = cv2.dilate(out, k)
    return out


# --------------------------------------------------------------------------- result
@dataclass(frozen=True, slots=True)
class EdgeResult:
    """Everything the edge method found in one frame.

    detections : the shared detection interface (corners in distorted full-resolution px)
    vertices_px : (M, 2) graph vertices used by the modules, distorted full-resolution px
    vertex_rc : (M, 2) logical (line boundary, column boundary) of each vertex within its
        component: module (r, c) has corners TL (r, c), TR (r, c+1), BR (r+1, c+1), BL (r+1, c)
    vertex_component : (M,) component id (0 = the largest connected module structure)
    module_component : (N,) component id of each detection
    module_vertices : (N, 4) indices into vertices_px of each module's TL, TR, BR, BL
    long_lines, short_lines : (A, 3), (B, 3) accepted lines in the working image, sorted top to
        bottom / left to right
    vp_long, vp_short : (3,) unit vanishing directions in the camera frame
    blur_kernel_px, focus : adaptive blur state after this frame
    cam_work : camera of the working (undistorted) image
    """

    detections: Detections
    vertices_px: np.ndarray
    vertex_rc: np.ndarray
    vertex_component: np.ndarray
    module_component: np.ndarray
    module_vertices: np.ndarray
    long_lines: np.ndarray
    short_lines: np.ndarray
    vp_long: np.ndarray
    vp_short: np.ndarray
    blur_kernel_px: int
    focus: float
    cam_work: CameraModel
    debug: dict = field(default_factory=dict)


def _sort_lines(lines: np.ndarray, center: np.ndarray, sign_axis: int) -> np.ndarray:
    """Orient lines so component `sign_axis` of the normal is >= 0, sort by offset at centre."""
    if len(lines) == 0:
        return lines, np.zeros(0, int)
    l = lines * np.where(lines[:, sign_axis] < 0, -1.0, 1.0)[:, None]
    key = -(l[:, 0] * center[0] + l[:, 1] * center[1] + l[:, 2])
    order = np.argsort(key)
    return l[order], order


def _quad_size(q: np.ndarray) -> tuple[float, float]:
    w = 0.5 * (np.linalg.norm(q[1] - q[0]) + np.linalg.norm(q[2] - q[3]))
    h = 0.5 * (np.linalg.norm(q[3] - q[0]) + np.linalg.norm(q[2] - q[1]))
    return float(w), float(h)


# --------------------------------------------------------------------------- detector
class EdgeDetector:
    """The edge method behind the shared detector protocol (``name``, ``detect``).

    Parameters
    ----------
    camera : camera model of the input images (default: H20T wide 1080p); inputs of another
        size use the same lens scaled to that size
    params : :class:`EdgeParams` (or keyword overrides through ``**overrides``)
    mask_fn : optional pre-segmentation, image BGR (H, W, 3) uint8 -> uint8 mask of PV area of
        any size (e.g. the 400x225 pre-segmentation U-Net); None disables it
    preset : optional named parameter set of :data:`EDGE_PRESETS` ("rgb", "thermal"), the base
        that ``**overrides`` modify (instead of ``params``)
    """

    name = "edge"

    def __init__(self, camera: CameraModel | None = None, params: EdgeParams | None = None,
                 mask_fn: MaskFn | None = None, preset: str | None = None, **overrides) -> None:
        if params is not None and preset is not None:
            raise ConfigError(f"edge: give params or preset={preset!r}, not both")
        base = params or (EdgeParams.preset(preset) if preset is not None else EdgeParams())
        if overrides:
            unknown = set(overrides) - set(EdgeParams.__dataclass_fields__)
            if unknown:
                raise ConfigError(f"edge: unknown parameter(s) {sorted(unknown)}")
            from dataclasses import replace

            base = replace(base, **overrides)
        self.params = base
        self.camera = camera or h20t_wide_1080p()
        self.mask_fn = mask_fn
        self.blur = AdaptiveBlur(base.focus_target, base.blur_kernel_min_px, base.blur_kernel_max_px)
        self._rect: dict[tuple[int, int], Rectification] = {}

    def rectification(self, width: int, height: int) -> Rectification:
        """Cached undistortion maps for an input size."""
        key = (width, height)
        if key not in self._rect:
            self._rect[key] = make_rectification(self.camera, width, height, self.params.max_dim_px)
        return self._rect[key]

    def _cells(self, l_sorted, s_sorted, s_ext, s_w, dist, l_ext=None, l_w=None, dist_short=None):
        """Graph, its 4-cycles and the size/aspect filters -> (graph, cells, quads, scores, vids)."""
        p = self.params
        graph = eg.build_line_graph(l_sorted, s_sorted, dist, p.support_near_px, p.support_min,
                                    short_extents=s_ext if p.extent_margin_px >= 0 else None,
                                    extent_margin_px=p.extent_margin_px, short_weights=s_w,
                                    min_separation_px=p.min_vertex_separation_px,
                                    long_extents=l_ext if p.extent_margin_px >= 0 else None,
                                    long_weights=l_w if l_ext is not None else None,
                                    dist_short_px=dist_short)
        cycles = eg.simple_4_cycles(graph.adjacency())
        support = {(int(a), int(b)): float(s) for (a, b), s in zip(graph.edges, graph.edge_support)}
        if p.module_size_m is not None:
            a0 = p.module_size_m[1] / p.module_size_m[0]
            aspect = (a0 / p.aspect_tolerance, a0 * p.aspect_tolerance)
        else:
            aspect = p.aspect_range
        cells, quads, scores, vids = [], [], [], []
        if cycles:  # all 4-cycles at once: the cells bounded by exactly two lines of each family
            cyc = np.asarray(cycles, int)
            vl = graph.vertex_lines[cyc]  # (C, 4, 2)
            ls, ss = np.sort(vl[..., 0], axis=1), np.sort(vl[..., 1], axis=1)
            ok = ((ls[:, 0] == ls[:, 1]) & (ls[:, 2] == ls[:, 3]) & (ls[:, 1] != ls[:, 2])
                  & (ss[:, 0] == ss[:, 1]) & (ss[:, 2] == ss[:, 3]) & (ss[:, 1] != ss[:, 2]))
            cyc, vl, ls, ss = cyc[ok], vl[ok], ls[ok], ss[ok]
            want = np.stack([np.stack([ls[:, 0], ss[:, 0]], 1), np.stack([ls[:, 0], ss[:, 2]], 1),
                             np.stack([ls[:, 2], ss[:, 2]], 1), np.stack([ls[:, 2], ss[:, 0]], 1)], 1)  # TL TR BR BL
            match = (vl[:, None, :, :] == want[:, :, None, :]).all(axis=3)  # (C, corner, cycle pos)
            order = np.take_along_axis(cyc, np.argmax(match, axis=2), axis=1)  # (C, 4) vertex ids
            q = graph.vertices_px[order]  # (C, 4, 2)
            w_px = 0.5 * (np.linalg.norm(q[:, 1] - q[:, 0], axis=1) + np.linalg.norm(q[:, 2] - q[:, 3], axis=1))
            h_px = 0.5 * (np.linalg.norm(q[:, 3] - q[:, 0], axis=1) + np.linalg.norm(q[:, 2] - q[:, 1], axis=1))
            good = ((p.side_range_px[0] <= np.minimum(w_px, h_px)) & (np.maximum(w_px, h_px) <= p.side_range_px[1])
                    & (aspect[0] <= h_px / w_px) & (h_px / w_px <= aspect[1]))
            for k in np.flatnonzero(good):
                o = order[k].tolist()
                ring = o + o[:1]
                sc = np.mean([support[(min(a, b), max(a, b))] for a, b in zip(ring[:-1], ring[1:])])
                cells.append((int(ls[k, 0]), int(ss[k, 0]), int(ls[k, 2]), int(ss[k, 2])))
                quads.append(q[k])
                scores.append(float(sc))
                vids.append(o)
        keep = _neighbour_size_filter(cells, quads, p.neighbour_ratio_max)
        sel = [i for i, k in enumerate(keep) if k]
        return (graph, [cells[i] for i in sel], [quads[i] for i in sel], [scores[i] for i in sel],
                [vids[i] for i in sel])

    def detect(self, image_bgr: np.ndarray) -> Detections:
        """Image BGR (H, W, 3) uint8 -> Detections (corners in distorted input pixels)."""
        return self.analyze(image_bgr).detections

    def analyze(self, image_bgr: np.ndarray) -> EdgeResult:
        """Run the whole method and return the detections with the graph vertices."""
        from inspector.vision.detector import StageClock, check_image

        check_image(image_bgr, "edge detector")
        p = self.params
        clock = StageClock()
        h_in, w_in = image_bgr.shape[:2]
        rect = self.rectification(w_in, h_in)
        ww, wh = rect.work_size
        gray = rectify_gray(image_bgr, rect)
        clock.lap("rectify")

        work_mask = None
        if self.mask_fn is not None:
            raw = np.asarray(self.mask_fn(image_bgr))
            if raw.ndim != 2 or raw.dtype != np.uint8:
                raise DetectorInputError(f"edge detector: mask_fn must return a 2D uint8 mask, got "
                                         f"shape {raw.shape} dtype {raw.dtype}")
            if raw.shape[1] > 480:  # e.g. a full-resolution mask: analyse it at pre-seg resolution
                raw = cv2.resize(raw, (400, max(int(round(400 * raw.shape[0] / raw.shape[1])), 1)),
                                 interpolation=cv2.INTER_NEAREST)
            work_mask = mask_to_work(presegmentation_keep(raw, p.mask_axis_dist), rect, p.mask_dilate_px)
            clock.lap("preseg")

        blurred = self.blur.apply(stretch_contrast(gray, p.stretch_percentiles))
        clock.lap("blur")

        edges, dx, dy = canny_with_gradients(blurred, p.canny_low, p.canny_high, p.canny_high_rel)
        if work_mask is not None:
            edges = cv2.bitwise_and(edges, work_mask)
        clock.lap("canny")

        ev, eu, ang, mag = edge_directions(edges, dx, dy)
        normal = dominant_normal_angle(ang, mag, np.radians(p.row_angle_deg), np.radians(p.row_angle_tol_deg))
        band = np.radians(p.long_band_deg)
        long_map, short_map = split_edges(edges.shape, ev, eu, ang, normal, band)
        if p.ridge_kernel_px > 1:
            long_map, short_map = frame_ridge_filter(blurred, long_map, short_map, normal, p.ridge_kernel_px,
                                                     p.ridge_rel, p.ridge_reach_px, p.ridge_polarity)
        if p.min_component_px > 0:
            short_map = drop_small_components(short_map, p.min_component_px, p.clutter_frac_min)
        th_res = np.radians(p.hough_theta_deg)
        lo_t, hi_t = normal - band, normal + band
        theta_range = (lo_t, hi_t) if lo_t >= 0 and hi_t <= np.pi else None
        l_min = p.long_weight_min if work_mask is None or p.mask_long_weight_min is None else p.mask_long_weight_min
        l_lines, l_votes = hough_lines(long_map, l_min, th_res, p.max_lines_per_family, theta_range)
        s_lines, s_votes, s_seg = hough_segments(short_map, p.short_weight_min, np.radians(p.short_theta_deg),
                                                 p.short_max_gap_px, p.max_lines_per_family)
        if len(s_lines):  # short family: directions outside the long band only
            s_ang = np.mod(np.arctan2(s_lines[:, 1], s_lines[:, 0]), np.pi)
            far = np.abs(np.mod(s_ang - normal + np.pi / 2, np.pi) - np.pi / 2) >= band
            s_lines, s_votes, s_seg = s_lines[far], s_votes[far], s_seg[far]
        clock.lap("hough")
        l_lines, l_votes = _crossing(l_lines, l_votes, ww, wh)
        s_lines, s_votes, s_seg = _crossing(s_lines, s_votes, ww, wh, s_seg)
        l_cl, l_w, _ = eg.cluster_lines(l_lines, l_votes, ww, wh, p.cluster_distance_px)
        s_cl, s_w, s_lab = eg.cluster_lines(s_lines, s_votes, ww, wh, p.cluster_distance_px, s_seg,
                                            p.segment_gap_px)
        s_ext = _cluster_extents(s_cl, s_seg, s_lab)
        clock.lap("cluster")
        k = rect.cam_work.k
        vp_long = vp_short = np.full(3, np.nan)
        debug: dict = {"n_hough": (len(l_lines), len(s_lines)), "n_clusters": (len(l_cl), len(s_cl))}
        if len(l_cl) >= 1 and len(s_cl) >= 1:
            tol = np.radians(p.vp_tol_deg)
            nl = eg.great_circle_normals(l_cl, k)
            ns = eg.great_circle_normals(s_cl, k)
            vp_long, vp_short, in_l, in_s, perp_err = eg.orthogonal_vanishing_directions(
                nl, l_w, ns, s_w, tol, np.radians(p.perp_tol_deg))
            debug["perp_error_deg"] = float(np.degrees(perp_err))
            l_cl, l_w, s_cl, s_ext, s_w = l_cl[in_l], l_w[in_l], s_cl[in_s], s_ext[in_s], s_w[in_s]
        else:
            l_cl, l_w, s_cl, s_ext, s_w = l_cl[:0], l_w[:0], s_cl[:0], s_ext[:0], s_w[:0]
        clock.lap("sphere")
        # refit the surviving lines to their edge pixels, then merge lines that met
        l_cl, _ = eg.refine_lines_raster(l_cl, long_map, p.refine_band_px, iterations=p.refine_iterations)
        s_cl, _ = eg.refine_lines_raster(s_cl, short_map, p.refine_band_px, s_ext, iterations=p.refine_iterations)
        l_cl, l_w, _ = _merge(l_cl, l_w, ww, wh, p.cluster_distance_px)
        s_cl, s_w, s_ext = _merge(s_cl, s_w, ww, wh, p.cluster_distance_px, s_ext, p.segment_gap_px)
        l_ext = None
        if p.long_run_gap_px > 0 and len(l_cl):
            # one segment per supported run (benches need not be collinear), refitted alone
            r_sup = max(int(np.floor(p.support_near_px)), 0)
            l_sup = cv2.dilate(long_map, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_sup + 1, 2 * r_sup + 1))) > 0
            par, l_ext, l_w = eg.support_runs(l_cl, l_sup, p.long_run_gap_px, p.short_weight_min)
            l_cl, _ = eg.refine_lines_raster(l_cl[par], long_map, p.refine_band_px, l_ext,
                                             iterations=p.refine_iterations)
            l_cl, l_w, l_ext = _merge(l_cl, l_w, ww, wh, p.cluster_distance_px, l_ext, p.long_run_gap_px)
        centre = np.array([(ww - 1) / 2.0, (wh - 1) / 2.0])
        l_sorted, l_order = _sort_lines(l_cl, centre, 1)
        if l_ext is not None:
            l_ext, l_w = l_ext[l_order], l_w[l_order]
        s_sorted, s_order = _sort_lines(s_cl, centre, 0)
        s_ext, s_w = s_ext[s_order], s_w[s_order]
        clock.lap("refine")

        r_near = int(np.floor(p.support_near_px))
        near = cv2.dilate(edges, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_near + 1, 2 * r_near + 1))) \
            if r_near > 0 else edges
        dist = np.where(near > 0, np.float32(0.0), np.float32(np.inf))  # 0 = an edge within support_near_px
        dist_short = None
        if p.family_support:  # graph edges supported by their own family's edge pixels only
            ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_near + 1, 2 * r_near + 1))
            near_l = cv2.dilate(long_map, ker) if r_near > 0 else long_map
            near_s = cv2.dilate(short_map, ker) if r_near > 0 else short_map
            dist = np.where(near_l > 0, np.float32(0.0), np.float32(np.inf))
            dist_short = np.where(near_s > 0, np.float32(0.0), np.float32(np.inf))
        if len(s_sorted):
            s_ext = eg.support_extents(s_sorted, s_ext, near > 0, p.short_max_gap_px + 2.0)
        graph, cells, quads, scores, vids = self._cells(l_sorted, s_sorted, s_ext, s_w, dist, l_ext, l_w, dist_short)
        # lines that bound no accepted cell (cell-grid lines, busbars, other structures) split
        # real modules into narrow cells: drop them and rebuild the graph once
        used_l = {c[0] for c in cells} | {c[2] for c in cells}
        used_s = {c[1] for c in cells} | {c[3] for c in cells}
        if cells and (len(used_l) < len(l_sorted) or len(used_s) < len(s_sorted)):
            kl, ks = sorted(used_l), sorted(used_s)
            l_sorted, s_sorted, s_ext, s_w = l_sorted[kl], s_sorted[ks], s_ext[ks], s_w[ks]
            if l_ext is not None:
                l_ext, l_w = l_ext[kl], l_w[kl]
            graph, cells, quads, scores, vids = self._cells(l_sorted, s_sorted, s_ext, s_w, dist, l_ext, l_w, dist_short)
        rc, comp = eg.logical_coordinates(cells)
        if p.module_size_m is not None and quads:
            quads = module_corners_from_cells(cells, quads, p.module_size_m, p.frame_width_m, p.module_gap_m,
                                              p.outer_frame_frac)
        clock.lap("graph")

        # output in distorted full-resolution pixels
        used = sorted({v for vs in vids for v in vs})
        remap = {v: i for i, v in enumerate(used)}
        vert_full = work_to_distorted_px(rect, graph.vertices_px[used]) if used else np.zeros((0, 2))
        vert_rc = np.zeros((len(used), 2), int)
        vert_comp = np.zeros(len(used), int)
        mods = []
        mod_vids = np.zeros((len(vids), 4), int)
        for n_mod, (vs, (r, c), cp, s) in enumerate(zip(vids, rc, comp, scores)):
            idx = [remap[v] for v in vs]
            mod_vids[n_mod] = idx
            for (dr, dc), i in zip(((0, 0), (0, 1), (1, 1), (1, 0)), idx):
                vert_rc[i] = (r + dr, c + dc)
                vert_comp[i] = cp
            q = work_to_distorted_px(rect, quads[n_mod])
            w_px, h_px = _quad_size(q)
            top = (q[1] - q[0]) + (q[2] - q[3])
            mods.append(ModuleDetection(
                corners_px=q.copy(), center_px=(float(q[:, 0].mean()), float(q[:, 1].mean())),
                size_px=(w_px, h_px), angle_rad=float(np.arctan2(top[1], top[0])), score=s,
                logical_rc=(int(r), int(c))))
        clock.lap("post")
        det = Detections(tuple(mods), clock.done(), "edge")
        return EdgeResult(det, vert_full, vert_rc, vert_comp, np.asarray(comp, int), mod_vids,
                          l_sorted, s_sorted, vp_long, vp_short, self.blur.kernel_px, self.blur.focus,
                          rect.cam_work, debug)


def _crossing(lines: np.ndarray, votes: np.ndarray, w: int, h: int, seg: np.ndarray | None = None):
    """Keep the lines that cross the image."""
    if len(lines) == 0:
        return (lines, votes) if seg is None else (lines, votes, seg)
    _, _, ok = eg.border_points(lines, w, h)
    return (lines[ok], votes[ok]) if seg is None else (lines[ok], votes[ok], seg[ok])


def _cluster_extents(cl: np.ndarray, seg: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Extent (2, 2) of each cluster's segments, projected on the cluster line."""
    out = np.zeros((len(cl), 2, 2))
    if len(cl) == 0:
        return out
    pts = np.asarray(seg, float).reshape(-1, 2)
    lab = np.repeat(np.asarray(labels, int), 2)
    l = cl[lab]
    t = pts[:, 0] * -l[:, 1] + pts[:, 1] * l[:, 0]
    foot = pts - (pts[:, 0] * l[:, 0] + pts[:, 1] * l[:, 1] + l[:, 2])[:, None] * l[:, :2]
    out[:, 0] = foot[eg._group_first(lab, -t)]
    out[:, 1] = foot[eg._group_first(lab, t)]
    return out


def _merge(lines: np.ndarray, weights: np.ndarray, w: int, h: int, dist_px: float,
           ext: np.ndarray | None = None, max_gap_px: float = 10.0):
    """Second clustering pass after refinement (lines that converged onto one edge)."""
    if len(lines) < 2:
        return lines, weights, ext
    if ext is None:
        lines, weights = _crossing(lines, weights, w, h)
        cl, cw, _ = eg.cluster_lines(lines, weights, w, h, dist_px)
        return cl, cw, None
    lines, weights, ext = _crossing(lines, weights, w, h, ext)
    cl, cw, lab = eg.cluster_lines(lines, weights, w, h, dist_px, ext, max_gap_px)
    return cl, cw, _cluster_extents(cl, ext, lab)


def module_corners_from_cells(cells, quads, module_size_m, frame_width_m: float, module_gap_m: float,
                              outer_frame_frac: float = 0.5) -> list:
    """Graph cells -> module corners (see EdgeParams.module_size_m), working pixels.

    Each side moves by a fraction of the module (inward +gap/2 where a neighbouring cell shares
    the side, outward -frame/2 on outer sides) through the homography of the unit square onto
    the cell.
    """
    w_m, h_m = module_size_m
    keys_lr = {(c[0], c[2], c[1]) for c in cells}  # (top, bottom, left)
    keys_rl = {(c[0], c[2], c[3]) for c in cells}  # (top, bottom, right)
    keys_tb = {(c[1], c[3], c[0]) for c in cells}  # (left, right, top)
    keys_bt = {(c[1], c[3], c[2]) for c in cells}  # (left, right, bottom)
    unit = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], np.float32)
    inner, outer = 0.5 * module_gap_m, -outer_frame_frac * frame_width_m
    out = []
    for (lt, sl, lb, sr), q in zip(cells, quads):
        d_left = inner if (lt, lb, sl) in keys_rl else outer
        d_right = inner if (lt, lb, sr) in keys_lr else outer
        d_top = inner if (sl, sr, lt) in keys_bt else outer
        d_bottom = inner if (sl, sr, lb) in keys_tb else outer
        s0, s1 = d_left / w_m, 1.0 - d_right / w_m
        t0, t1 = d_top / h_m, 1.0 - d_bottom / h_m
        hmg = cv2.getPerspectiveTransform(unit, np.asarray(q, np.float32))
        st = np.array([[s0, t0], [s1, t0], [s1, t1], [s0, t1]], np.float64).reshape(-1, 1, 2)
        out.append(cv2.perspectiveTransform(st, hmg).reshape(4, 2))
    return out


def _neighbour_size_filter(cells, quads, ratio_max: float) -> np.ndarray:
    """Drop cells whose width (height) deviates from the median of their line (column)."""
    n = len(cells)
    keep = np.ones(n, bool)
    if n == 0:
        return keep
    q = np.asarray(quads, float).reshape(-1, 4, 2)
    sizes = np.column_stack([
        0.5 * (np.linalg.norm(q[:, 1] - q[:, 0], axis=1) + np.linalg.norm(q[:, 2] - q[:, 3], axis=1)),
        0.5 * (np.linalg.norm(q[:, 3] - q[:, 0], axis=1) + np.linalg.norm(q[:, 2] - q[:, 1], axis=1))])
    for key_idx, dim in (((0, 2), 0), ((1, 3), 1)):
        groups: dict[tuple[int, int], list[int]] = {}
        for i, c in enumerate(cells):
            groups.setdefault((c[key_idx[0]], c[key_idx[1]]), []).append(i)
        for members in groups.values():
            if len(members) < 3:
                continue
            med = np.median(sizes[members, dim])
            for i in members:
                r = sizes[i, dim] / med
                if r > ratio_max or r < 1.0 / ratio_max:
                    keep[i] = False
    return keep

"""Semantic structure from module detections (paper: "Inference of semantic structure from
bounding box detections").

Pipeline (`infer_structure`), each step a pure function:

1. `border_and_overlap_filter`: drop detections touching the image border (incomplete
   modules) and every pair overlapping by more than 20 % of the smaller box.
2. `representative_size`: the box at the 75th size percentile (favours the large, near
   modules), measured along / across the flight direction.
3. `size_filter`: drop boxes whose along/across extents diverge from the representative one
   (`perspective_size_filter`: from a robust affine size model over the image instead)
   (optionally also from the size expected from the planned distance).
4. `fit_lines`: sequential RANSAC on the (undistorted) box centres, residual 20 % of the
   representative height, deterministic for a seed; then the parallelism check.
5. `shape_outliers`: drop a line member whose aspect (side width / height) diverges from
   that of its neighbours on the line (a module-sized false box on the ground of a bench gap
   fills the gap but is not shaped like the modules either side; issue 10).
6. `sequence_line`: order each line along the flight direction; spacings normalised by the
   local box width give the missing detections (holes) and the bench-gap candidates
   (1 + th) d_med < d < 2 (1 - th) d_med.
7. `group_rows`: lines whose spacing is about one module height belong to the same row.
8. `gap_fillers`: drop a member whose column partner on the adjacent line of its row falls into
   a gap candidate of that line while its width diverges from its neighbours' (a false box on
   the ground of a bench gap that one line shows; issue 10), and sequence its line again.

Everything is in image pixels; centres are undistorted with the camera model before line
fitting (straight rows are straight only without lens distortion).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from inspector.camera import CameraModel, undistort_pixels
from inspector.types import ModuleDetection


@dataclass(frozen=True, slots=True)
class StructureParams:
    """Thresholds of the structure inference (paper defaults).

    border_margin_px : a detection with a corner closer than this to the border is dropped [px]
    max_overlap : drop both detections of a pair overlapping by more than this fraction [-]
    size_percentile : percentile of the representative box [%]
    size_tol : accepted relative divergence of along/across extents from the representative [-]
    size_model : "constant" (the paper: one representative size) or "affine" (the expected size
        varies affinely over the image, fitted robustly: perspective in oblique views) [-]
    shape_tol : accepted relative divergence of a line member's aspect (side width / height)
        from the median of its up to 2 + 2 line neighbours; None = no check [-]
    filler_tol : accepted relative divergence of the side width of a member standing over a gap
        candidate of the adjacent line of its row from its line neighbours'; None = no check [-]
    expected_size_px : optional (along, across) size expected from the planned distance [px]
    expected_size_tol : accepted relative divergence from expected_size_px [-]
    ransac_residual : RANSAC residual threshold as a fraction of the representative height [-]
    ransac_trials : random pair samples per line (all pairs are used when fewer) [-]
    min_line_modules : smallest number of detections forming a line [-]
    max_line_angle_deg : a line may deviate this much from the flight direction [deg]
    parallel_tol_deg : parallelism check against the dominant line direction [deg]
    gap_th : the paper's th for gap candidates [-]
    row_group_factor : lines closer than this many box heights form one row [-]
    seed : RANSAC seed (deterministic output)
    """

    border_margin_px: float = 1.0
    max_overlap: float = 0.2
    size_percentile: float = 75.0
    size_tol: float = 0.4
    size_model: str = "affine"
    shape_tol: float | None = 0.25
    filler_tol: float | None = 0.12
    expected_size_px: tuple[float, float] | None = None
    expected_size_tol: float = 0.5
    ransac_residual: float = 0.2
    ransac_trials: int = 400
    min_line_modules: int = 3
    max_line_angle_deg: float = 20.0
    parallel_tol_deg: float = 5.0
    gap_th: float = 0.1
    row_group_factor: float = 1.25
    seed: int = 0


@dataclass(frozen=True, slots=True)
class Spacing:
    """The step between consecutive detections i -> i+1 of a line (indices into Line.members).

    ratio : centre distance / mean along-line width of the two boxes [-]
    ratio_med : ratio / median ratio of the line (the paper's d_ij / d_med) [-]
    kind : "joint" (one pitch), "gap" (a bench-gap candidate: (1+th) < ratio_med < 2(1-th)),
           or "wide" (>= 2(1-th): missing detections, or a bench gap wider than a module)
    holes : missing detections under the missing-module hypothesis [-]
    """

    i: int
    ratio: float
    ratio_med: float
    kind: str
    holes: int


@dataclass(frozen=True, slots=True)
class Line:
    """Detections on one fitted line, ordered along the flight direction.

    members : indices into Structure.detections, in flight order
    positions : sequence position of each member (holes from missing detections skipped)
    t_px : along-line coordinate of each member's undistorted centre [px]
    point_px, direction : the fitted line (undistorted px; unit direction along the flight)
    offset_px : signed perpendicular coordinate of the line (along the image "down" normal) [px]
    spacings : one Spacing per consecutive member pair
    """

    members: tuple[int, ...]
    positions: tuple[int, ...]
    t_px: np.ndarray
    point_px: np.ndarray
    direction: np.ndarray
    offset_px: float
    spacings: tuple[Spacing, ...]

    def __len__(self) -> int:
        return len(self.members)


@dataclass(frozen=True, slots=True)
class GapCandidate:
    """A spacing of a line that may be a bench gap (to be confirmed by `anchors`)."""

    line: int
    a: int  # index into Line.members of the module before the gap (flight order)
    b: int  # index of the module after
    ratio_med: float
    wide: bool  # spacing >= 2(1-th) d_med (could also be missing detections)


@dataclass(frozen=True, slots=True)
class Structure:
    """The semantic structure of one frame.

    detections : the detections that survived the filters (Line.members index these)
    centers_u_px : (N, 2) their undistorted centres [px]
    extents_px : (N, 2) their (along, across) extents w.r.t. the flight direction [px]
    raw : every input detection (anchors use it to see border-cut modules)
    lines : fitted lines, ordered top -> bottom in the image (by offset_px)
    rows : groups of line indices belonging to one physical row (top -> bottom)
    gap_candidates : spacings that may be bench gaps
    rep_size_px : representative (along, across) size [px]
    flight_dir_px : unit image direction of the flight used for ordering
    dropped : reason -> count of removed detections
    """

    detections: tuple[ModuleDetection, ...]
    centers_u_px: np.ndarray
    extents_px: np.ndarray
    raw: tuple[ModuleDetection, ...]
    lines: tuple[Line, ...]
    rows: tuple[tuple[int, ...], ...]
    gap_candidates: tuple[GapCandidate, ...]
    rep_size_px: tuple[float, float]
    flight_dir_px: np.ndarray
    dropped: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- filters


def border_and_overlap_filter(dets: Sequence[ModuleDetection], width: int, height: int,
                              margin_px: float = 1.0, max_overlap: float = 0.2) -> tuple[np.ndarray, dict]:
    """Indices of detections fully inside the image that overlap no other by > max_overlap.

    Overlap of a pair = intersection area / area of the smaller box (so a small false box inside
    a module is caught too). Both boxes of an overlapping pair are discarded, as in the paper.
    """
    import cv2

    n = len(dets)
    if n == 0:
        return np.zeros(0, int), {"border": 0, "overlap": 0}
    corners = np.array([d.corners_px for d in dets], float).reshape(n, 4, 2)
    inside = ((corners[..., 0] >= margin_px) & (corners[..., 0] <= width - 1 - margin_px)
              & (corners[..., 1] >= margin_px) & (corners[..., 1] <= height - 1 - margin_px)).all(axis=1)
    idx = np.flatnonzero(inside)
    areas = np.array([abs(cv2.contourArea(corners[i].astype(np.float32))) for i in idx])
    centres = corners[idx].mean(axis=1)
    radius = np.linalg.norm(corners[idx] - centres[:, None], axis=2).max(axis=1)
    bad = np.zeros(len(idx), bool)
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    close = np.argwhere(np.triu(dist < (radius[:, None] + radius[None]), 1))
    for a, b in close:
        inter, _ = cv2.intersectConvexConvex(corners[idx[a]].astype(np.float32), corners[idx[b]].astype(np.float32))
        small = min(areas[a], areas[b])
        if small <= 0 or inter / small > max_overlap:
            bad[a] = bad[b] = True
    keep = idx[~bad]
    return keep, {"border": int(n - len(idx)), "overlap": int(bad.sum())}


def extents_along(corners_px: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(N, 2) extents of quads (N, 4, 2) along `direction` and across it [px]."""
    d = np.asarray(direction, float)
    nrm = np.array([-d[1], d[0]])
    c = np.asarray(corners_px, float)
    return np.stack([np.ptp(c @ d, axis=1), np.ptp(c @ nrm, axis=1)], axis=1)


def side_widths(corners_px: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(N,) distance along `direction` between the midpoints of each quad's two side edges [px].

    Unlike the extent (`extents_along`), this is the module's own width seen along the line: an
    obliquely viewed module is a parallelogram whose extent along the line also contains the
    slant of its side edges, which would make the spacing ratios of one line vary with the
    view angle (near and far modules of an oblique PPA1 view differ by ~25 %).
    """
    t = np.sort(np.asarray(corners_px, float).reshape(-1, 4, 2) @ np.asarray(direction, float), axis=1)
    return 0.5 * (t[:, 2] + t[:, 3]) - 0.5 * (t[:, 0] + t[:, 1])


def representative_size(extents_px: np.ndarray, percentile: float = 75.0) -> tuple[float, float]:
    """The (along, across) size of the box at the given percentile of box area [px]."""
    if len(extents_px) == 0:
        return 0.0, 0.0
    area = extents_px[:, 0] * extents_px[:, 1]
    k = int(np.argsort(area)[min(len(area) - 1, int(round(percentile / 100.0 * (len(area) - 1))))])
    return float(extents_px[k, 0]), float(extents_px[k, 1])


def size_filter(extents_px: np.ndarray, rep: tuple[float, float], tol: float,
                expected: tuple[float, float] | None = None, expected_tol: float = 0.5) -> np.ndarray:
    """Boolean mask: extents within `tol` (relative) of the representative, and of `expected` if given."""
    e = np.asarray(extents_px, float)
    r = np.asarray(rep, float)
    ok = (np.abs(e - r) <= tol * r).all(axis=1)
    if expected is not None:
        x = np.asarray(expected, float)
        ok &= (np.abs(e - x) <= expected_tol * x).all(axis=1)
    return ok


# --------------------------------------------------------------------------- lines


def perspective_size_filter(centres_px: np.ndarray, extents_px: np.ndarray, seed_ok: np.ndarray, tol: float,
                            image_size: tuple[int, int], min_boxes: int = 8, iterations: int = 3) -> np.ndarray:
    """Boolean mask: extents within `tol` (relative) of a size that varies affinely over the image.

    In an oblique view (PPA2's far neighbouring rows, PPB's approach) the modules near the top
    of the image are much smaller than those at the bottom, so a single representative size
    drops whole far lines. The log of the along/across extents is fitted as an affine function
    of the image position, starting from the boxes that pass the representative-size rule
    (`seed_ok`) and refitted on the inliers; with fewer than `min_boxes` seeds the seed mask is
    returned unchanged.

    Parameters
    ----------
    centres_px : (N, 2) box centres [px]
    extents_px : (N, 2) (along, across) extents [px]
    seed_ok : (N,) mask of the representative-size rule
    tol : accepted relative divergence [-]
    image_size : (width, height) [px]
    """
    e = np.maximum(np.asarray(extents_px, float), 1e-6)
    c = np.asarray(centres_px, float)
    ok = np.asarray(seed_ok, bool).copy()
    if ok.sum() < min_boxes:
        return ok
    w, h = image_size
    x = np.stack([np.ones(len(c)), c[:, 0] / w - 0.5, c[:, 1] / h - 0.5], axis=1)
    y = np.log(e)
    for _ in range(iterations):
        coef, *_ = np.linalg.lstsq(x[ok], y[ok], rcond=None)
        rel = np.exp(y - x @ coef) - 1.0
        new = (np.abs(rel) <= tol).all(axis=1)
        if new.sum() < min_boxes:
            break
        if (new == ok).all():
            break
        ok = new
    return ok


def _tls_line(pts: np.ndarray, direction_hint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares line through points: (point, unit direction oriented like the hint)."""
    c = pts.mean(axis=0)
    if len(pts) < 2:
        return c, direction_hint
    _, _, vt = np.linalg.svd(pts - c)
    d = vt[0]
    if d @ direction_hint < 0:
        d = -d
    return c, d


def fit_lines(centers_px: np.ndarray, residual_px: float, flight_dir_px: np.ndarray, min_points: int = 3,
              max_angle_deg: float = 20.0, trials: int = 400, seed: int = 0) -> list[np.ndarray]:
    """Sequential RANSAC: repeatedly fit the line with most inliers (distance < residual_px).

    Candidate lines come from pairs of centres (all pairs when few, else `trials` random pairs
    from a seeded generator) whose direction is within max_angle_deg of the flight direction.
    Each accepted line is refined by total least squares on its inliers. Returns inlier index
    arrays, one per line; a point belongs to at most one line.
    """
    return [g for g, _ in _fit_lines_tls(centers_px, residual_px, flight_dir_px, min_points, max_angle_deg,
                                         trials, seed)]


def _fit_lines_tls(centers_px: np.ndarray, residual_px: float, flight_dir_px: np.ndarray, min_points: int = 3,
                   max_angle_deg: float = 20.0, trials: int = 400,
                   seed: int = 0) -> list[tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]]:
    """`fit_lines` plus each line's final TLS fit (point, direction) on its members, so the
    caller does not refit it (same values as ``_tls_line(centers_px[g], flight_dir_px)``)."""
    pts = np.asarray(centers_px, float)
    fd = np.asarray(flight_dir_px, float) / np.linalg.norm(flight_dir_px)
    remaining = np.arange(len(pts))
    rng = np.random.default_rng(seed)
    cos_max = np.cos(np.radians(max_angle_deg))
    lines = []
    while len(remaining) >= min_points:
        p = pts[remaining]
        m = len(p)
        if m * (m - 1) // 2 <= trials:
            ia, ib = np.triu_indices(m, 1)
        else:
            ia = rng.integers(0, m, trials)
            ib = rng.integers(0, m, trials)
            ok = ia != ib
            ia, ib = ia[ok], ib[ok]
        v = p[ib] - p[ia]
        nv = np.linalg.norm(v, axis=1)
        ok = nv > 1e-6
        ia, ib, v, nv = ia[ok], ib[ok], v[ok], nv[ok]
        u = v / nv[:, None]
        ok = np.abs(u @ fd) >= cos_max
        ia, u = ia[ok], u[ok]
        if len(ia) == 0:
            break
        nrm = np.stack([-u[:, 1], u[:, 0]], axis=1)
        dist = np.abs(nrm @ p.T - np.einsum("kj,kj->k", nrm, p[ia])[:, None])  # (K, m)
        inl = dist < residual_px
        score = inl.sum(axis=1) - 1e-3 * np.where(inl, dist, 0).sum(axis=1) / residual_px
        best = int(np.argmax(score))
        members = np.flatnonzero(inl[best])
        if len(members) < min_points:
            break
        # refine (two rounds of TLS + re-selection)
        fitted = None  # (members, TLS) of the last fit: reused when the selection did not change
        for _ in range(2):
            c, d = _tls_line(p[members], fd)
            fitted = (members, (c, d))
            n2 = np.array([-d[1], d[0]])
            members_new = np.flatnonzero(np.abs((p - c) @ n2) < residual_px)
            if len(members_new) < min_points:
                break
            members = members_new
        if fitted is not None and np.array_equal(fitted[0], members):
            c, d = fitted[1]
        else:
            c, d = _tls_line(p[members], fd)
        if abs(d @ fd) < cos_max:
            # the refined line is too steep: drop the seed points' claim and stop trying this set
            remaining = np.delete(remaining, members[:1])
            continue
        lines.append((remaining[members], (c, d)))
        remaining = np.delete(remaining, members)
    return lines


def _neighbour_ratio(x: np.ndarray, k: int = 2) -> np.ndarray:
    """x[i] / median of its up to k neighbours on each side, minus 1 (nan without neighbours)."""
    x = np.asarray(x, float)
    n = len(x)
    if n < 2:
        return np.full(n, np.nan)
    offs = np.r_[np.arange(-k, 0), np.arange(1, k + 1)]
    j = np.arange(n)[:, None] + offs[None, :]
    ok = (j >= 0) & (j < n)
    srt = np.sort(np.where(ok, x[np.clip(j, 0, n - 1)], np.inf), axis=1)  # missing neighbours last
    c = ok.sum(axis=1)  # >= 1 (n >= 2)
    r = np.arange(n)
    ref = 0.5 * (srt[r, (c - 1) // 2] + srt[r, c // 2])  # median of the c neighbours
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ref > 0, x / ref - 1.0, np.nan)


def shape_outliers(aspect: np.ndarray, tol: float, k: int = 2) -> np.ndarray:
    """Boolean mask of the members of one ordered line whose aspect diverges from their neighbours'.

    The size filters compare a box with the whole frame (the representative or a perspective size
    model), so a false box about one module across passes them. Along one line the modules are
    copies of each other seen almost alike (perspective changes their aspect slowly), so a
    member whose aspect differs from the median of its up to k neighbours on each side by more
    than `tol` (relative) is not one of them: in a thermal view the sunlit ground of a bench
    gap about one module wide is as bright as the modules, and the detector's box there is
    wider and lower than the modules either side (issue 10, ppa2-thermal).

    Parameters
    ----------
    aspect : (N,) side width / across-line height of the line's members, in flight order [-]
    tol : accepted relative divergence [-]
    k : neighbours on each side [-]
    """
    a = np.asarray(aspect, float)
    if len(a) < 3:
        return np.zeros(len(a), bool)
    return np.abs(_neighbour_ratio(a, k)) > tol  # nan (no positive reference) compares False


def gap_fillers(widths_px: np.ndarray, partner_t_px: np.ndarray, other_t_px: np.ndarray,
                other_widths_px: np.ndarray, other_kinds: Sequence[str], tol: float) -> np.ndarray:
    """Boolean mask of the members of one line that fill a bench gap the adjacent line shows.

    The modules of a bench stand in columns, so a bench gap runs through every line. Where
    one line shows a gap candidate (a "gap" or "wide" spacing) and the adjacent line a member
    standing in that column, one of the two is wrong: a missed detection on the first line, or
    a false box on the ground of the gap on the second (in a thermal view the sunlit ground of
    a gap about one module wide is as bright as the modules; issue 10). The false box is not
    shaped like a module of its line: it spans the gap. So a member is a filler when its column
    partner (its centre moved by its own height vector onto the adjacent line) falls between the
    facing edges of a gap candidate there and its side width diverges from the median of its
    up to 2 + 2 line neighbours by more than `tol` (relative). A member over a missed detection
    keeps its module width and stays.

    Parameters
    ----------
    widths_px : (N,) side widths of the line's members, in flight order [px]
    partner_t_px : (N,) along-line coordinate of each member's column partner on the adjacent line [px]
    other_t_px, other_widths_px : (M,) centres' along-line coordinates and side widths of the
        adjacent line's members, in flight order [px]
    other_kinds : (M - 1,) Spacing.kind of the adjacent line
    tol : accepted relative width divergence [-]
    """
    w = np.asarray(widths_px, float)
    out = np.zeros(len(w), bool)
    if len(w) < 3:
        return out
    ot, ow = np.asarray(other_t_px, float), np.asarray(other_widths_px, float)
    lo = ot[:-1] + 0.5 * ow[:-1]  # facing edge after member i of the adjacent line
    hi = ot[1:] - 0.5 * ow[1:]  # ... and before member i + 1
    in_gap = np.array([k in ("gap", "wide") for k in other_kinds], bool)
    if not in_gap.any():
        return out
    tp = np.asarray(partner_t_px, float)[:, None]
    over = (in_gap[None] & (lo[None] < tp) & (tp < hi[None])).any(axis=1)
    return over & (np.abs(_neighbour_ratio(w)) > tol)  # nan compares False


def sequence_line(t_px: np.ndarray, width_px: np.ndarray, th: float = 0.1) -> tuple[tuple[int, ...], tuple[Spacing, ...]]:
    """Sequence positions from the spacing of ordered centres along a line.

    The spacing d_ij of neighbours is normalised by the mean along-line width of the two boxes
    (perspective-invariant: one module pitch has ratio ~1.02 wherever it is in the image), then
    by the median over the line (the paper's d_med). A step with ratio_med >= 2(1-th) leaves
    round(ratio_med) - 1 holes (missed detections); (1+th) < ratio_med < 2(1-th) is a gap
    candidate; anything else is an inter-module joint.
    """
    t = np.asarray(t_px, float)
    w = np.asarray(width_px, float)
    if len(t) < 2:
        return tuple(range(len(t))), ()
    d = np.diff(t)
    ratio = d / np.maximum(0.5 * (w[:-1] + w[1:]), 1e-6)
    med = float(np.median(ratio))
    # the median is robust unless most steps are long; a pitch is never below ~1 box width
    base = med if med < 2 * (1 - th) * max(1.0, float(np.min(ratio))) else float(np.min(ratio))
    base = max(base, 1e-6)
    rel = ratio / base
    pos = [0]
    sp = []
    for i, (r, q) in enumerate(zip(ratio, rel)):
        if q >= 2 * (1 - th):
            holes = max(1, int(round(q)) - 1)
            kind = "wide"
        elif q > 1 + th:
            holes, kind = 0, "gap"
        else:
            holes, kind = 0, "joint"
        sp.append(Spacing(i, float(r), float(q), kind, holes))
        pos.append(pos[-1] + 1 + holes)
    return tuple(pos), tuple(sp)


def group_rows(offsets_px: Sequence[float], heights_px: Sequence[float], factor: float = 1.25) -> list[tuple[int, ...]]:
    """Group lines into rows (top -> bottom).

    Consecutive lines belong to one row when their perpendicular distance is below `factor`
    times the mean across-line height of their boxes: lines of one bench are one module
    height (+ a joint) apart, rows are separated by ground.
    """
    off = np.asarray(offsets_px, float)
    hh = np.asarray(heights_px, float)
    order = np.argsort(off)
    groups: list[list[int]] = []
    for k in order:
        if groups:
            last = groups[-1][-1]
            if off[k] - off[last] <= factor * 0.5 * (hh[k] + hh[last]):
                groups[-1].append(int(k))
                continue
        groups.append([int(k)])
    return [tuple(g) for g in groups]


def vanishing_point_deviation_deg(points_px: np.ndarray, dirs: np.ndarray, weights: np.ndarray,
                                  tol_deg: float) -> np.ndarray:
    """Angle of each line to the direction towards the best common vanishing point [deg].

    Lines parallel in the world converge in a perspective image, so a strongly oblique view of
    a row (PPB's approach to the bench end) fails a plain angle check although every line is a
    line of modules. The vanishing point (homogeneous, possibly at infinity) is chosen among the
    intersections of line pairs as the one most lines (by weight) point at within `tol_deg`, then
    refined by weighted least squares on its inlier lines.

    Parameters
    ----------
    points_px : (L, 2) a point of each line (undistorted px)
    dirs : (L, 2) unit line directions
    weights : (L,) line weights (e.g. member counts)
    tol_deg : inlier tolerance of the vote [deg]
    """
    p = np.asarray(points_px, float)
    d = np.asarray(dirs, float)
    w = np.asarray(weights, float)
    n = len(p)
    # homogeneous lines l = (a, b, c): a x + b y + c = 0, normal (a, b) unit
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
    lines = np.concatenate([nrm, -(nrm * p).sum(axis=1, keepdims=True)], axis=1)

    def dev_to(v: np.ndarray) -> np.ndarray:
        to = np.stack([v[0] - v[2] * p[:, 0], v[1] - v[2] * p[:, 1]], axis=1)
        nt = np.linalg.norm(to, axis=1)
        c = np.abs((to * d).sum(axis=1)) / np.maximum(nt, 1e-12)
        return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))

    best, best_score = None, -1.0
    for i in range(n):
        for j in range(i + 1, n):
            v = np.cross(lines[i], lines[j])
            if np.linalg.norm(v) < 1e-12:
                continue
            v = v / np.linalg.norm(v)
            score = float(w[dev_to(v) <= tol_deg].sum())
            if score > best_score:
                best, best_score = v, score
    if best is None:
        return np.full(n, 180.0)
    inl = dev_to(best) <= tol_deg
    if inl.sum() < 3:  # two lines always meet somewhere: no evidence of a common vanishing point
        return np.full(n, 180.0)
    _, _, vt = np.linalg.svd(lines[inl] * w[inl, None])
    v = vt[-1]
    if (dev_to(v)[inl] <= tol_deg).all():
        best = v
    # a vanishing point among the lines is a fan of crossing lines, not a perspective row
    spread = float(np.ptp(p[inl] @ nrm[inl].mean(axis=0))) if inl.any() else 0.0
    if abs(best[2]) > 1e-12:
        vp = best[:2] / best[2]
        if np.linalg.norm(p[inl] - vp, axis=1).min() < 2.0 * max(spread, 1.0):
            return np.full(n, 180.0)
    return dev_to(best)


# --------------------------------------------------------------------------- pipeline


def _height_vectors(corners_px: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(N, 2) bottom-edge midpoint minus top-edge midpoint of quads (N, 4, 2) [px]."""
    d = np.asarray(direction, float)
    nrm = np.array([-d[1], d[0]])
    if nrm[1] < 0:
        nrm = -nrm
    c = np.asarray(corners_px, float).reshape(-1, 4, 2)
    o = np.argsort(c @ nrm, axis=1)
    top = np.take_along_axis(c, o[:, :2, None], axis=1).mean(axis=1)
    bot = np.take_along_axis(c, o[:, 2:, None], axis=1).mean(axis=1)
    return bot - top


def _drop_gap_fillers(lines: tuple[Line, ...], rows: Sequence[tuple[int, ...]], corners: np.ndarray,
                      centres_u: np.ndarray, params: StructureParams) -> tuple[tuple[Line, ...], int]:
    """`gap_fillers` over the adjacent line pairs of every row; the lines that lost members are
    sequenced again (a line left with fewer than `min_line_modules` keeps its members)."""
    drop: dict[int, set[int]] = {}
    for g in rows:
        for li, lj in zip(g[:-1], g[1:]):
            for a, b, sgn in ((li, lj, 1.0), (lj, li, -1.0)):  # a's partners are one height down (up)
                la, lb = lines[a], lines[b]
                if len(la) < 3 or not any(sp.kind in ("gap", "wide") for sp in lb.spacings):
                    continue
                ma, mb = list(la.members), list(lb.members)
                partner = centres_u[ma] + sgn * _height_vectors(corners[ma], la.direction)
                tb = (partner - lb.point_px) @ lb.direction
                other_t = (centres_u[mb] - lb.point_px) @ lb.direction
                bad = gap_fillers(side_widths(corners[ma], la.direction), tb, other_t,
                                  side_widths(corners[mb], lb.direction), [sp.kind for sp in lb.spacings],
                                  params.filler_tol)
                drop.setdefault(a, set()).update(int(ma[i]) for i in np.flatnonzero(bad))
    out, n = list(lines), 0
    for li, ms in drop.items():
        ln = lines[li]
        keep = [k for k, m in enumerate(ln.members) if m not in ms]
        if not ms or len(keep) < params.min_line_modules:
            continue
        members = tuple(ln.members[k] for k in keep)
        t = ln.t_px[keep]
        positions, spacings = sequence_line(t, side_widths(corners[list(members)], ln.direction), params.gap_th)
        out[li] = Line(members, positions, t, ln.point_px, ln.direction, ln.offset_px, spacings)
        n += len(ln) - len(members)
    return tuple(out), n


def infer_structure(detections: Sequence[ModuleDetection], cam: CameraModel,
                    flight_dir_px: Sequence[float] = (1.0, 0.0),
                    params: StructureParams = StructureParams()) -> Structure:
    """Filter detections, fit lines, order them along the flight and find holes and gap candidates.

    Parameters
    ----------
    detections : one frame's module detections (distorted pixels)
    cam : intrinsics, for the border test and undistortion of the centres
    flight_dir_px : image direction in which the camera sweeps along the row (sequence order);
        (1, 0) = modules move from right to left, so positions increase to the right [-]
    params : thresholds (paper defaults)
    """
    raw = tuple(detections)
    fd = np.asarray(flight_dir_px, float)
    if fd.shape != (2,) or not np.isfinite(fd).all() or np.linalg.norm(fd) < 1e-9:
        raise ValueError(f"flight_dir_px = {flight_dir_px!r} must be a non-zero 2-vector")
    if params.size_model not in ("constant", "affine"):
        raise ValueError(f"size_model = {params.size_model!r} must be 'constant' or 'affine'")
    fd = fd / np.linalg.norm(fd)
    keep, dropped = border_and_overlap_filter(raw, cam.width, cam.height, params.border_margin_px, params.max_overlap)
    corners = np.array([raw[i].corners_px for i in keep], float).reshape(-1, 4, 2)
    ext = extents_along(corners, fd) if len(keep) else np.zeros((0, 2))
    rep = representative_size(ext, params.size_percentile)
    ok = size_filter(ext, rep, params.size_tol, params.expected_size_px, params.expected_size_tol) if len(keep) else np.zeros(0, bool)
    if params.size_model == "affine" and len(keep):
        ok = perspective_size_filter(corners.mean(axis=1), ext, ok, params.size_tol, (cam.width, cam.height))
        if params.expected_size_px is not None:
            x = np.asarray(params.expected_size_px, float)
            ok &= (np.abs(ext - x) <= params.expected_size_tol * x).all(axis=1)
    dropped["size"] = int((~ok).sum())
    keep, corners, ext = keep[ok], corners[ok], ext[ok]
    dets = tuple(raw[i] for i in keep)
    if len(dets):
        rep = representative_size(ext, params.size_percentile)
        centres = np.array([d.center_px for d in dets], float)
        centres_u = undistort_pixels(cam, centres)
    else:
        centres_u = np.zeros((0, 2))
    empty = Structure(dets, centres_u, ext, raw, (), (), (), rep, fd, dropped)
    if len(dets) < params.min_line_modules:
        dropped["no_line"] = len(dets)
        return empty
    fits = _fit_lines_tls(centres_u, params.ransac_residual * rep[1], fd, params.min_line_modules,
                          params.max_line_angle_deg, params.ransac_trials, params.seed)
    if not fits:
        dropped["no_line"] = len(dets)
        return empty
    groups = [g for g, _ in fits]
    tls = [t for _, t in fits]  # (point, direction) of every line, fitted once
    # parallelism check against the dominant (most populated, length-weighted) direction
    dirs = np.array([d for _, d in tls])
    wts = np.array([len(g) for g in groups], float)
    ang = np.arctan2(dirs[:, 1], dirs[:, 0])
    ref = float(np.arctan2((np.sin(ang) * wts).sum(), (np.cos(ang) * wts).sum()))
    dev = np.degrees(np.abs((ang - ref + np.pi) % (2 * np.pi) - np.pi))
    if (dev > params.parallel_tol_deg).any() and len(groups) >= 2:
        # an oblique view: parallel rows converge to a common vanishing point in the image
        cents = np.array([centres_u[g].mean(axis=0) for g in groups])
        dev = np.minimum(dev, vanishing_point_deviation_deg(cents, dirs, wts, params.parallel_tol_deg))
    parallel = dev <= params.parallel_tol_deg
    dropped["not_parallel"] = int(sum(len(g) for g, p in zip(groups, parallel) if not p))
    groups = [g for g, p in zip(groups, parallel) if p]
    tls = [t for t, p in zip(tls, parallel) if p]
    down = np.array([-np.sin(ref), np.cos(ref)])  # image normal pointing "down" for a rightward line
    if down[1] < 0:
        down = -down
    built = []
    n_shape = 0
    for g, (c, d) in zip(groups, tls):
        t = (centres_u[g] - c) @ d
        o = np.argsort(t)
        members = tuple(int(x) for x in np.asarray(g)[o])
        t_sorted = t[o]
        if params.shape_tol is not None:
            asp = side_widths(corners[list(members)], d) / np.maximum(ext[list(members), 1], 1e-6)
            bad = shape_outliers(asp, params.shape_tol)
            if bad.any() and (~bad).sum() >= params.min_line_modules:
                n_shape += int(bad.sum())
                members = tuple(m for m, b in zip(members, bad) if not b)
                t_sorted = t_sorted[~bad]
        positions, spacings = sequence_line(t_sorted, side_widths(corners[list(members)], d), params.gap_th)
        built.append((float(c @ down), members, positions, t_sorted, c, d, spacings))
    dropped["shape"] = n_shape
    built.sort(key=lambda b: b[0])
    lines = tuple(Line(m, p, t, c, d, off, sp) for off, m, p, t, c, d, sp in built)
    heights = [float(np.median(ext[list(ln.members), 1])) for ln in lines]
    rows = tuple(group_rows([ln.offset_px for ln in lines], heights, params.row_group_factor))
    n_fill = 0
    if params.filler_tol is not None:
        lines, n_fill = _drop_gap_fillers(lines, rows, corners, centres_u, params)
    dropped["gap_filler"] = n_fill
    cands = []
    for li, ln in enumerate(lines):
        for s in ln.spacings:
            if s.kind in ("gap", "wide"):
                cands.append(GapCandidate(li, s.i, s.i + 1, s.ratio_med, s.kind == "wide"))
    used = set(m for ln in lines for m in ln.members)
    dropped["off_line"] = int(len(dets) - len(used) - n_shape - n_fill)
    return Structure(dets, centres_u, ext, raw, lines, rows, tuple(cands), rep, fd, dropped)

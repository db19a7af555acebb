"""Visual anchor points (paper: "Detection of Visual Anchor Points for Navigation").

Two anchor types, training-free, working on any detector's `Structure`:

- **bench gaps**: spacing candidates (1 + th) d_med < d_ij < 2 (1 - th) d_med from
  `structure` (plus "wide" spacings, which may be missing modules or a gap wider than a
  module) confirmed by the intensity histogram of the transition patch between the two
  modules: a gap shows ground/shadow, an inter-module joint shows module frames and cells,
  a missed module shows module cells. A candidate is confirmed when its patch histogram is
  far (Bhattacharyya distance) from both the adjacent module interiors and the adjacent
  joints of the same line, so it works whether the ground is darker (the paper's case) or
  lighter than the modules, and for light and dark module types.
- **bench ends**: the first/last column of a row group with nothing beyond it: no detection
  (not even a border-cut one) on the line within `end_clearance` module pitches, that space
  fully inside the image, and the patch just beyond the end unlike a module.

The gap point is the centre of the gap: the mean of the facing outer corners of the top line
and of the bottom line of the row group, i.e. midway between the facing bench ends at
mid-height of the bench (DESIGN.md), in distorted pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from inspector.vision.structure import Structure, side_widths


@dataclass(frozen=True, slots=True)
class AnchorParams:
    """Anchor thresholds.

    hist_bins : intensity histogram bins [-]
    min_hist_dist : smallest Bhattacharyya distance of a confirmed gap patch to the adjacent
        module interiors and joints [-]
    patch_min_width : transition patch width at least this fraction of the module width [-]
    patch_height : patch height as a fraction of the module height (centred) [-]
    end_clearance : empty pitches required beyond a bench end (must exceed the bench gap) [-]
    end_module_dist : Bhattacharyya distance the beyond-end patch must keep from modules [-]
    align_tol : ends / gaps of different lines match within this fraction of a pitch [-]
    """

    hist_bins: int = 16
    min_hist_dist: float = 0.18
    patch_min_width: float = 0.3
    patch_height: float = 0.6
    end_clearance: float = 2.0
    end_module_dist: float = 0.3
    align_tol: float = 0.5


def detector_anchor_params(detector_name: str) -> AnchorParams:
    """Anchor parameters of the association for a detector (missions and `inspector replay`).

    The bench-end test's grey-level histogram cue (the patch beyond an end must not look like a
    module) guards against an end column the detector missed. With the learned detectors it is
    no usable cue on the rendered plants: on U-Net PPA1 frames true ends scored 0.23-0.33 against
    the modules (the next module of an interior one 0.09-0.23, p99), on PPB one line of five
    0.04 (dark grass), so the default 0.3 rejected every end; their misses are rare (99.9-100 %
    detection success on fresh ppa1/ppb replicas, weights/MODEL_CARD.md), so only the geometric
    evidence is kept (nothing detected within 2 pitches beyond, every line ending at the same
    column, inside the image), with the N-of-2N confirmation and the later gap re-checks. The
    edge method misses end columns (an off-by-one start on the short mission without the cue):
    it keeps the anchors' default.
    """
    if detector_name.startswith(("unet", "yolo")):
        return AnchorParams(end_module_dist=0.02)
    return AnchorParams()


@dataclass(frozen=True, slots=True)
class GapAnchor:
    """A confirmed bench gap of one row group.

    row_group : index into Structure.rows
    pairs : (line, a, b) per line where it was seen (a, b index Line.members, flight order)
    point_px : gap centre (distorted px) at mid-height of the row group
    score : the largest histogram distance over the lines (confidence) [-]; inf without image
    """

    row_group: int
    pairs: tuple[tuple[int, int, int], ...]
    point_px: tuple[float, float]
    score: float


@dataclass(frozen=True, slots=True)
class BenchEndAnchor:
    """A bench end: side "start" (before the first module along the flight) or "end"."""

    row_group: int
    side: str
    members: tuple[tuple[int, int], ...]  # (line, index into Line.members) of the end modules
    point_px: tuple[float, float]  # outer edge centre of the end column, mid-height
    score: float


@dataclass(frozen=True, slots=True)
class Anchors:
    gaps: tuple[GapAnchor, ...]
    ends: tuple[BenchEndAnchor, ...]


# --------------------------------------------------------------------------- patches


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


def patch_histogram(gray: np.ndarray, centre_px: np.ndarray, along: np.ndarray, half_len_px: float,
                    half_h_px: float, bins: int = 32) -> np.ndarray | None:
    """Normalised intensity histogram of an oriented rectangle (None if outside the image)."""
    import cv2

    a = np.asarray(along, float) / np.linalg.norm(along)
    ax, ay = float(a[0]), float(a[1])
    nx, ny = -ay, ax
    cx, cy = float(centre_px[0]), float(centre_px[1])
    hl, hh = float(half_len_px), float(half_h_px)
    # corners c -+ a*hl -+ n*hh in plain floats (~3x faster than small numpy arrays, same values)
    xs = (cx - ax * hl - nx * hh, cx + ax * hl - nx * hh, cx + ax * hl + nx * hh, cx - ax * hl + nx * hh)
    ys = (cy - ay * hl - ny * hh, cy + ay * hl - ny * hh, cy + ay * hl + ny * hh, cy - ay * hl + ny * hh)
    h, w = gray.shape[:2]
    if not all(map(math.isfinite, xs + ys)):
        return None
    x0, y0 = math.floor(min(xs)), math.floor(min(ys))
    x1, y1 = math.ceil(max(xs)) + 1, math.ceil(max(ys)) + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    roi = gray[y0:y1, x0:x1]
    mask = np.zeros(roi.shape, np.uint8)
    poly = np.array([[round(x - x0), round(y - y0)] for x, y in zip(xs, ys)], np.int32)
    cv2.fillPoly(mask, [poly], 255)
    hist = cv2.calcHist([roi], [0], mask, [bins], [0, 256]).ravel()
    total = float(hist.sum())  # = pixels under the mask (uint8 values all fall in [0, 256))
    if total == 0:
        return None
    return hist / max(total, 1e-9)


def hist_distance(h1: np.ndarray, h2: np.ndarray) -> float:
    """Bhattacharyya distance of two normalised histograms (0 = identical, 1 = disjoint)."""
    bc = float(np.sum(np.sqrt(np.asarray(h1) * np.asarray(h2))))
    return float(np.sqrt(max(0.0, 1.0 - bc)))


def _facing(corners: np.ndarray, along: np.ndarray, forward: bool) -> np.ndarray:
    """The two corners of a quad on its forward (or backward) side along `along`, top first."""
    t = corners @ along
    k = np.argsort(t)[-2:] if forward else np.argsort(t)[:2]
    pts = corners[k]
    nrm = np.array([-along[1], along[0]])
    if nrm[1] < 0:
        nrm = -nrm
    return pts[np.argsort(pts @ nrm)]


class _LinePatches:
    """Transition patches of one line (helper of `detect_gaps` / `detect_bench_ends`).

    Patch histograms are memoised: within a frame the gap scores, the joint and module
    references and the bench-end checks share one `_LinePatches` per line (`_line_patches`).
    """

    def __init__(self, s: Structure, li: int, gray: np.ndarray | None, p: AnchorParams) -> None:
        self.s, self.li, self.gray, self.p = s, li, gray, p
        ln = s.lines[li]
        self.line = ln
        self.along = ln.direction
        idx = list(ln.members)
        self.w = float(np.median(side_widths(np.array([s.detections[i].corners_px for i in idx], float), self.along)))
        self.h = float(np.median(s.extents_px[idx, 1]))
        self._joint_ref: np.ndarray | None = None
        self._joint_spread = 0.0
        self._module_ref: np.ndarray | None = None
        self._transitions: dict[tuple[int, int], np.ndarray | None] = {}
        self._interiors: dict[int, np.ndarray | None] = {}

    def corners(self, k: int) -> np.ndarray:
        return np.asarray(self.s.detections[self.line.members[k]].corners_px, float)

    def transition(self, a: int, b: int) -> np.ndarray | None:
        if self.gray is None:
            return None
        if (a, b) not in self._transitions:
            self._transitions[(a, b)] = self._transition(a, b)
        return self._transitions[(a, b)]

    def _transition(self, a: int, b: int) -> np.ndarray | None:
        fa = _facing(self.corners(a), self.along, True)
        fb = _facing(self.corners(b), self.along, False)
        c = 0.25 * (fa.sum(axis=0) + fb.sum(axis=0))
        gap = float(np.median((fb - fa) @ self.along))
        half = max(0.5 * gap * 0.8, 0.5 * self.p.patch_min_width * self.w)
        return patch_histogram(self.gray, c, self.along, half, 0.5 * self.p.patch_height * self.h, self.p.hist_bins)

    def joint_reference(self) -> tuple[np.ndarray | None, float]:
        """Mean histogram of the line's joint patches and their median distance to it."""
        if self._joint_ref is None and self.gray is not None:
            hs = [self.transition(sp.i, sp.i + 1) for sp in self.line.spacings if sp.kind == "joint"]
            hs = [h for h in hs if h is not None]
            if len(hs) >= 2:
                ref = np.mean(hs, axis=0)
                self._joint_ref = ref
                self._joint_spread = float(np.median([hist_distance(h, ref) for h in hs]))
        return self._joint_ref, self._joint_spread

    def interior(self, k: int) -> np.ndarray | None:
        """Histogram of the central part of module k."""
        if self.gray is None:
            return None
        if k not in self._interiors:
            self._interiors[k] = self._interior(k)
        return self._interiors[k]

    def _interior(self, k: int) -> np.ndarray | None:
        c = self.corners(k).mean(axis=0)
        return patch_histogram(self.gray, c, self.along, 0.3 * self.w, 0.5 * self.p.patch_height * self.h,
                               self.p.hist_bins)

    def gap_score(self, a: int, b: int) -> float | None:
        """How unlike its surroundings the transition a -> b looks (0 = alike, 1 = disjoint).

        The smaller of the Bhattacharyya distances to the two modules' interiors and to the
        nearest joints of the same line (same bench, same module type, same lighting): a missed
        module looks like the interiors, a joint like the joints, a bench gap like neither.
        """
        h = self.transition(a, b)
        if h is None:
            return None
        refs = [self.interior(a), self.interior(b)]
        sp = self.line.spacings
        for j in (a - 1, b):
            if 0 <= j < len(sp) and sp[j].kind == "joint":
                refs.append(self.transition(j, j + 1))
        refs = [r for r in refs if r is not None]
        if len(refs) < 3:  # no adjacent joint: use the line's mean joint appearance
            ref, _ = self.joint_reference()
            if ref is None:
                return None
            refs.append(ref)
        return float(min(hist_distance(h, r) for r in refs))

    def module_reference(self) -> np.ndarray | None:
        if self._module_ref is None and self.gray is not None:
            hs = [self.interior(k) for k in range(len(self.line))]
            hs = [h for h in hs if h is not None]
            if hs:
                self._module_ref = np.mean(hs, axis=0)
        return self._module_ref


def _line_patches(cache: dict | None, s: Structure, li: int, gray: np.ndarray | None,
                  p: AnchorParams) -> _LinePatches:
    """The frame's `_LinePatches` of line li (one per line and frame when `cache` is a dict)."""
    if cache is None:
        return _LinePatches(s, li, gray, p)
    lp = cache.get(li)
    if lp is None:
        lp = cache[li] = _LinePatches(s, li, gray, p)
    return lp


# --------------------------------------------------------------------------- gaps


def detect_gaps(s: Structure, image: np.ndarray | None, params: AnchorParams = AnchorParams(),
                _patches: dict | None = None) -> list[GapAnchor]:
    """Bench gaps confirmed by transition-patch histograms, merged over the lines of each row group.

    Without an image only the paper's spacing candidates (not the "wide" ones) are returned,
    with score inf. `_patches` (internal): the frame's per-line patch cache.
    """
    gray = None if image is None else _gray(image)
    patches = {} if _patches is None else _patches
    found: dict[int, list[tuple[int, int, int, float]]] = {}
    li_group = {li: gi for gi, g in enumerate(s.rows) for li in g}
    for cand in s.gap_candidates:
        lp = _line_patches(patches, s, cand.line, gray, params)
        if gray is None:
            if cand.wide:
                continue
            score = float("inf")
        else:
            sc = lp.gap_score(cand.a, cand.b)
            if sc is None or sc < params.min_hist_dist:
                continue
            score = sc
        found.setdefault(li_group[cand.line], []).append((cand.line, cand.a, cand.b, score))
    out = []
    wide_of = {(c.line, c.a): c.wide for c in s.gap_candidates}
    for gi, items in found.items():
        # merge per-line gaps whose intervals (facing edge to facing edge) overlap
        along = s.lines[s.rows[gi][0]].direction
        ref_o = _group_ref(s, gi, along)
        spans = []
        for li, a, b, sc in items:
            fa = _facing(np.asarray(s.detections[s.lines[li].members[a]].corners_px, float), along, True)
            fb = _facing(np.asarray(s.detections[s.lines[li].members[b]].corners_px, float), along, False)
            t0, t1 = _col_span(s, li, a, b, along, ref_o)
            spans.append((t0, t1, fa, fb))
        order = np.argsort([sp[0] for sp in spans])
        clusters: list[list[int]] = []
        for k in order:
            if clusters and spans[k][0] < max(spans[j][1] for j in clusters[-1]):
                clusters[-1].append(int(k))
            else:
                clusters.append([int(k)])
        for cl in clusters:
            if _contradicted(s, gi, [items[k][0] for k in cl], spans[cl[0]][0], spans[cl[0]][1], along, ref_o):
                continue
            # a "wide" pair (a gap next to a missed module) locates the gap badly: use the
            # narrow pairs of the cluster when there are any
            narrow = [k for k in cl if not wide_of.get((items[k][0], items[k][1]), False)]
            use = sorted(narrow or cl, key=lambda k: s.lines[items[k][0]].offset_px)
            shifts = [0.0 if narrow else _locate_in_wide(s, items[k][0], items[k][1], items[k][2], along, gray, params,
                                                         patches)
                      for k in use]
            shift = along * float(np.mean(shifts))
            offs = [s.lines[j].offset_px for j in s.rows[gi]]
            top_line, bot_line = s.rows[gi][0], s.rows[gi][-1]
            if items[use[0]][0] == top_line and items[use[-1]][0] == bot_line and len(use) > 1:
                # midway between the facing bench ends, at mid-height: the outer corners
                top, bot = spans[use[0]], spans[use[-1]]
                c = np.mean([top[2][0], top[3][0], bot[2][1], bot[3][1]], axis=0) + shift
            else:
                nrm = np.array([-along[1], along[0]])
                if nrm[1] < 0:
                    nrm = -nrm
                pts = []
                for k, sh in zip(use, shifts):
                    li, a, b, _ = items[k]
                    fa, fb = spans[k][2], spans[k][3]
                    c = np.mean([fa[0], fa[1], fb[0], fb[1]], axis=0) + along * sh
                    # a line's point moves to the mid-height of the row group along the
                    # modules' own height direction (slanted in an oblique view)
                    hv = 0.5 * (_down_vector(np.asarray(s.detections[s.lines[li].members[a]].corners_px, float), along)
                                + _down_vector(np.asarray(s.detections[s.lines[li].members[b]].corners_px, float), along))
                    dn = float(hv @ nrm)
                    move = 0.5 * (min(offs) + max(offs)) - s.lines[li].offset_px
                    pts.append(c + (hv * move / dn if abs(dn) > 1e-6 else nrm * move))
                c = np.mean(pts, axis=0)
            its = [items[k] for k in sorted(cl, key=lambda k: s.lines[items[k][0]].offset_px)]
            out.append(GapAnchor(gi, tuple((li, a, b) for li, a, b, _ in its), (float(c[0]), float(c[1])),
                                 float(max(it[3] for it in its))))
    return out


def _group_ref(s: Structure, gi: int, along: np.ndarray) -> float:
    """Reference across-line coordinate of a row group (mean of its module centres) [px]."""
    nrm = np.array([-along[1], along[0]])
    idx = [m for li in s.rows[gi] for m in s.lines[li].members]
    return float(np.mean(np.array([s.detections[m].center_px for m in idx], float) @ nrm))


def _col_span(s: Structure, li: int, a: int, b: int, along: np.ndarray, ref_o: float) -> tuple[float, float]:
    """Along-line interval between modules a and b of line li in column coordinates [px].

    The facing edges are slid along the modules' own height direction to the row group's
    reference height `ref_o`, so that the same column boundary of different lines gets the same
    coordinate also where an oblique view slants the columns.
    """
    ln = s.lines[li]
    ca = np.asarray(s.detections[ln.members[a]].corners_px, float)
    cb = np.asarray(s.detections[ln.members[b]].corners_px, float)
    nrm = np.array([-along[1], along[0]])
    hv = 0.5 * (_down_vector(ca, along) + _down_vector(cb, along))
    dn = float(hv @ nrm)
    slant = float(hv @ along) / dn if abs(dn) > 1e-6 else 0.0
    fa, fb = _facing(ca, along, True), _facing(cb, along, False)
    ta = float(np.mean(fa @ along - slant * (fa @ nrm - ref_o)))
    tb = float(np.mean(fb @ along - slant * (fb @ nrm - ref_o)))
    return ta, tb


def gap_seen_across(s: Structure, gap: GapAnchor) -> bool:
    """True when every line of the gap's row group shows modules on both sides of the gap.

    A line where the pair itself was missed (a dropped detection) still counts when it has
    modules before and after the gap span (column coordinates, `_col_span`); a module cut by the
    image border (`Structure.raw`, dropped by the structure's border filter) on the line within
    one pitch of the span counts as well: the line is seen up to the gap and beyond it. A line
    cut by the image border before the gap does not: the gap is then not fully seen.
    """
    gi = gap.row_group
    li0, a0, b0 = gap.pairs[0]
    along = s.lines[s.rows[gi][0]].direction
    ref_o = _group_ref(s, gi, along)
    t0, t1 = _col_span(s, li0, a0, b0, along, ref_o)
    seen = {li for li, _, _ in gap.pairs}
    nrm = np.array([-along[1], along[0]])
    for li in s.rows[gi]:
        if li in seen:
            continue
        ts = []
        for m in s.lines[li].members:
            c = np.asarray(s.detections[m].corners_px, float)
            hv = _down_vector(c, along)
            dn = float(hv @ nrm)
            slant = float(hv @ along) / dn if abs(dn) > 1e-6 else 0.0
            ctr = c.mean(axis=0)
            ts.append(float(ctr @ along - slant * (ctr @ nrm - ref_o)))
        ts = np.asarray(ts)
        before, after = (ts < t0).any(), (ts > t1).any()
        if not (before and after) and len(ts):
            # border-cut modules on this line just beyond the span (centre within one pitch of it)
            mem = np.array([s.detections[m].center_px for m in s.lines[li].members], float)
            off = float(np.median(mem @ nrm))
            h = float(np.median(s.extents_px[list(s.lines[li].members), 1]))
            pitch = float(np.median(s.extents_px[list(s.lines[li].members), 0]))
            for d in s.raw:
                c = np.asarray(d.center_px, float)
                if abs(float(c @ nrm) - off) > 0.5 * h:
                    continue
                dv = _down_vector(np.asarray(d.corners_px, float), along)
                dn = float(dv @ nrm)
                slant = float(dv @ along) / dn if abs(dn) > 1e-6 else 0.0
                tc = float(c @ along - slant * (c @ nrm - ref_o))
                before |= t0 - pitch < tc < t0
                after |= t1 < tc < t1 + pitch
        if not (before and after):
            return False
    return True


def _contradicted(s: Structure, gi: int, lines_seen: list[int], t0: float, t1: float, along: np.ndarray,
                  ref_o: float) -> bool:
    """True when another line of the row group shows a plain joint across [t0, t1]
    (a bench gap runs through every line of the bench; column coordinates, `_col_span`)."""
    for li in s.rows[gi]:
        if li in lines_seen:
            continue
        ln = s.lines[li]
        for sp in ln.spacings:
            if sp.kind != "joint":
                continue
            a, b = _col_span(s, li, sp.i, sp.i + 1, along, ref_o)
            if min(b, t1) - max(a, t0) > -0.5 * max(abs(t1 - t0), 1.0) and a < t1 and b > t0:
                return True
    return False


def _locate_in_wide(s: Structure, li: int, a: int, b: int, along: np.ndarray, gray: np.ndarray | None,
                    params: AnchorParams, patches: dict | None = None) -> float:
    """Along-line shift [px] of the gap centre from the middle of a wide spacing a -> b.

    A wide spacing is either a bench gap wider than a module (the gap fills the span: shift 0)
    or a missed module next to a narrower gap. The missed module is where a module-sized patch
    at one end of the span looks like the module interiors while the rest does not; the gap
    centre is then the middle of the rest of the span.
    """
    if gray is None:
        return 0.0
    lp = _line_patches(patches, s, li, gray, params)
    fa = _facing(lp.corners(a), along, True).mean(axis=0)
    fb = _facing(lp.corners(b), along, False).mean(axis=0)
    span = float((fb - fa) @ along)
    pitch = 1.02 * lp.w
    if span < pitch + 0.3 * lp.w:  # no room for a module and a gap
        return 0.0
    refs = [r for r in (lp.interior(a), lp.interior(b)) if r is not None]
    if not refs:
        return 0.0
    half_h = 0.5 * params.patch_height * lp.h

    def module_like(centre: np.ndarray) -> float:
        h = patch_histogram(gray, centre, along, 0.3 * lp.w, half_h, params.hist_bins)
        return float("inf") if h is None else min(hist_distance(h, r) for r in refs)

    rest = span - pitch
    d_a = module_like(fa + along * 0.5 * pitch)  # a missed module right after a
    d_b = module_like(fb - along * 0.5 * pitch)  # ... or right before b
    d_gap_a = module_like(fb - along * 0.5 * rest)  # the rest of the span if the module is at a
    d_gap_b = module_like(fa + along * 0.5 * rest)
    cands = []
    if d_a < params.min_hist_dist and d_gap_a >= params.min_hist_dist:
        cands.append((d_a, 0.5 * span - 0.5 * rest))  # gap centre moves towards b
    if d_b < params.min_hist_dist and d_gap_b >= params.min_hist_dist:
        cands.append((d_b, -(0.5 * span - 0.5 * rest)))
    if not cands:
        return 0.0
    return float(min(cands)[1])


def _down_vector(corners: np.ndarray, along: np.ndarray) -> np.ndarray:
    """A quad's height vector: bottom-edge midpoint minus top-edge midpoint [px]."""
    nrm = np.array([-along[1], along[0]])
    if nrm[1] < 0:
        nrm = -nrm
    o = np.argsort(np.asarray(corners, float) @ nrm)
    return corners[o[2:]].mean(axis=0) - corners[o[:2]].mean(axis=0)


# --------------------------------------------------------------------------- bench ends


def _same_column(s: Structure, ends: list[tuple[int, int]], along: np.ndarray, tol_px: float) -> bool:
    """True when the given end modules (one per line, lines top -> bottom) stack as one column.

    Going down the column, each module's centre is the previous one's centre moved by that
    module's own height vector (bottom-edge midpoint minus top-edge midpoint): in an oblique
    view the column runs slanted to the line normal, so comparing along-line coordinates alone
    would reject a true end.
    """
    cs = [np.asarray(s.detections[s.lines[li].members[k]].corners_px, float) for li, k in ends]
    nrm = np.array([-along[1], along[0]])
    if nrm[1] < 0:
        nrm = -nrm
    for c0, c1 in zip(cs[:-1], cs[1:]):
        o = np.argsort(c0 @ nrm)
        down = c0[o[2:]].mean(axis=0) - c0[o[:2]].mean(axis=0)
        pred = c0.mean(axis=0) + down
        if abs((c1.mean(axis=0) - pred) @ along) > tol_px:
            return False
    return True


def detect_bench_ends(s: Structure, image: np.ndarray | None, width: int, height: int,
                      params: AnchorParams = AnchorParams(), _patches: dict | None = None) -> list[BenchEndAnchor]:
    """Row-group ends with nothing beyond them (see the module docstring)."""
    gray = None if image is None else _gray(image)
    patches = {} if _patches is None else _patches
    raw_c = np.array([d.center_px for d in s.raw], float).reshape(-1, 2)
    out = []
    for gi, group in enumerate(s.rows):
        for side in ("start", "end"):
            ends = []
            for li in group:
                ln = s.lines[li]
                k = 0 if side == "start" else len(ln) - 1
                ends.append((li, k))
            along = s.lines[group[0]].direction
            sign = -1.0 if side == "start" else 1.0
            w = float(np.median(s.extents_px[[s.lines[li].members[k] for li, k in ends], 0]))
            h = float(np.median(s.extents_px[[s.lines[li].members[k] for li, k in ends], 1]))
            # every line of the group ends at the same column (a line whose end module was
            # missed is one pitch short: then this is not a confirmed end in this frame)
            if not _same_column(s, ends, along, params.align_tol * w):
                continue
            ok = True
            score = float("inf")
            pts = []
            for li, k in ends:
                lp = _line_patches(patches, s, li, gray, params)
                c = np.asarray(s.detections[s.lines[li].members[k]].corners_px, float)
                outer = _facing(c, along, side == "end")
                edge_mid = outer.mean(axis=0)
                pts.append(outer)
                far = edge_mid + sign * along * params.end_clearance * lp.w * 1.02
                if not (0 <= far[0] <= width - 1 and 0 <= far[1] <= height - 1):
                    ok = False
                    break
                # no detection (even border-cut) beyond the end on this line within the clearance
                nrm = np.array([-along[1], along[0]])
                rel = raw_c - edge_mid
                beyond = sign * (rel @ along)
                across = np.abs(rel @ nrm)
                if ((beyond > 0) & (beyond < params.end_clearance * lp.w * 1.02 + 0.5 * lp.w) & (across < 0.5 * lp.h)).any():
                    ok = False
                    break
                if gray is not None:
                    mref = lp.module_reference()
                    hb = patch_histogram(gray, edge_mid + sign * along * 0.5 * lp.w, along, 0.3 * lp.w,
                                         0.5 * params.patch_height * lp.h, params.hist_bins)
                    if mref is None or hb is None:
                        ok = False
                        break
                    dist = hist_distance(hb, mref)
                    score = min(score, dist)
                    if dist < params.end_module_dist:
                        ok = False
                        break
            if not ok:
                continue
            allp = np.concatenate(pts)
            c = allp.mean(axis=0)
            out.append(BenchEndAnchor(gi, side, tuple(ends), (float(c[0]), float(c[1])), score))
    return out


def detect_anchors(s: Structure, image: np.ndarray | None, width: int, height: int,
                   params: AnchorParams = AnchorParams()) -> Anchors:
    """Bench gaps and bench ends of one frame (one grey conversion, histograms shared)."""
    gray = None if image is None else _gray(image)
    patches: dict = {}
    return Anchors(tuple(detect_gaps(s, gray, params, patches)),
                   tuple(detect_bench_ends(s, gray, width, height, params, patches)))

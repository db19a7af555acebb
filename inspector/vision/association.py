"""Association of tracked detections with the plant model (paper: "Anchor Point Initialization
and Module Tracking").

`Associator` keeps, per track id, the module the track was identified as: (line, k) where k is
the *chain index* of the column along the inspected row (all columns of all benches of the
row, bench 0 col 0 first; a bench gap does not take a chain index).

Per frame:
1. `structure.infer_structure` orders the detections along the flight and groups lines into
   rows; `anchors.detect_anchors` finds bench ends and histogram-confirmed bench gaps;
   `tracking.ModuleTracker` carries track ids.
2. The inspected row is the row group carrying the identified tracks (before initialisation:
   the group nearest to where the predicted pose projects the row, else the image centre);
   other row groups (neighbouring rows) are never associated.
3. Initialisation at a bench end (chain index 0 or K-1 by side and flight direction) or at a
   bench gap (which gap: the one the predicted pose projects nearest).
4. Within each line, chain indices are propagated from the identified detections (seeds)
   with the model's metric spacing: a step between neighbours of box-width ratio r is the
   number of columns n whose model spacing (bench gaps included) best explains r, so missed
   detections and bench gaps are told apart by the model. The seed agreeing with most other
   identified detections wins (a wrong track cannot flip the line).
5. Re-check at every confirmed gap: the modules either side must straddle a bench boundary of
   the model. If not, the shift to the nearest boundary is applied to every track when the
   PnP reprojection residual confirms it (an off-by-one association is repaired); where the
   lines disagree, each line seen at a gap gets its own shift (one line gone off alone).

Output per frame: `Association` with the module ids, their image points and world points
(centres for CNN detections, the 4 corners for the edge method), consumed by the localizer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from inspector.camera import CameraModel, project_points
from inspector.plant import Plant
from inspector.types import Detections, ModuleDetection, Pose
from inspector.vision.anchors import AnchorParams, Anchors, _down_vector, detect_anchors, gap_seen_across
from inspector.vision.structure import Structure, StructureParams, infer_structure
from inspector.vision.tracking import ModuleTracker, TrackerParams


@dataclass(frozen=True, slots=True)
class AssociationParams:
    """direction : +1 when the flight goes towards increasing columns of the row, -1 backwards;
    col_dir_px : image direction of increasing columns when no predicted pose is given [-];
    init : "end", "gap" or "any": which anchors may initialise the association; "none": the
        associator never initialises itself and waits to be seeded (`seed_association_from_pose`
        after a mid-row track loss, where a dead-reckoned pose is known to a fraction of a column);
    kind : "auto" (corners when every detection has logical_rc, i.e. the edge method),
        "center" or "corner";
    max_shift : largest correction (columns) accepted at a gap re-check [-];
    lost_frames : frames without any identified detection before re-initialisation [-];
    repair_residual_gain : a repair needs PnP residual <= this x the current residual [-];
    init_max_offset_m : a bench end (or a bench gap) initialises only within this distance along
        the row of the model end (gap) projected with the predicted pose (GNSS + model offset
        budget) [m];
    row_check_margin : before initialisation the row group nearest the projected row is refused
        where the predicted pose is this many times farther from the PnP camera with its ids than
        with another row's (`Associator._row_ratio`), and a farther group is taken where it is this
        many times nearer. Measured ratios: 2.2-2.7 (ppa2-thermal seed 9090 frames 64-69, the
        row behind, two lines), 1.36-1.56 (seed 9090 frames 117-124, the row behind, one line's
        corners), 1.05 (RGB ppa2 seed 2 frame 0, the inspected row with a 4.8 m range error: the
        PnP pose alone cannot tell, the image rule can) [-];
    step_measure : how a hole or gap of a line is counted against the model's column spacing:
        "pitch" (in the line's own fitted joint pitch, `pitch_steps`) or "width" (the paper's
        centre distance / mean width of the two boxes; before session 6)."""

    direction: int = 1
    col_dir_px: tuple[float, float] = (1.0, 0.0)
    init: str = "any"
    kind: str = "auto"
    max_shift: int = 3
    lost_frames: int = 10
    repair_residual_gain: float = 0.7
    init_max_offset_m: float = 6.0
    row_check_margin: float = 1.25
    step_measure: str = "pitch"


def _seed_lines_across(s: Structure, gi: int, seeds: dict[int, list[tuple[int, int]]],
                       tol_frac: float = 0.35) -> dict[int, list[tuple[int, int]]]:
    """Seeds for the lines of row group `gi` that have none, from a seeded line of the group: the
    module of the same column sits one module height (the quad's own, slanted, height vector) per
    line below or above. A detection within `tol_frac` of a module width of that prediction takes
    the column. Used at a gap initialisation where a line's pair was missed or wide."""
    from inspector.vision.anchors import _down_vector

    group = list(s.rows[gi])
    src = [li for li in group if seeds.get(li)]
    if not src:
        return seeds
    along = s.lines[group[0]].direction
    for li in group:
        if li not in seeds or seeds[li]:
            continue
        lf = min(src, key=lambda x: abs(group.index(x) - group.index(li)))
        steps = group.index(li) - group.index(lf)  # lines are ordered top -> bottom
        cand = np.array([s.detections[m].center_px for m in s.lines[li].members], float).reshape(-1, 2)
        got = []
        for i, k in seeds[lf]:
            m = s.lines[lf].members[i]
            c = np.asarray(s.detections[m].corners_px, float)
            pred = c.mean(axis=0) + steps * _down_vector(c, along)
            w = float(s.extents_px[m, 0])
            d = np.linalg.norm(cand - pred, axis=1) if cand.size else np.array([])
            if d.size and float(d.min()) <= tol_frac * w:
                got.append((int(np.argmin(d)), int(k)))
        seeds[li] = got
    return seeds


@dataclass(frozen=True, slots=True)
class AssociatedDetection:
    """One detection of the frame with its track and (if associated) module id."""

    detection: ModuleDetection
    track_id: int
    module_id: str | None
    line: int | None  # row line of the inspected row, None if not associated
    chain_k: int | None  # chain column index along the row


@dataclass(frozen=True, slots=True)
class GapPoint:
    """A bench gap of the inspected row seen in this frame (distorted px), labelled by the model."""

    u_px: float
    v_px: float
    row: int
    bench_a: int
    bench_b: int


@dataclass(frozen=True, slots=True)
class FrameAnchors:
    gaps: tuple[GapPoint, ...]  # inspected row first, then neighbouring rows' (their own row label)
    bench_end: bool  # a row end of the inspected row is in view and confirmed
    raw: Anchors | None = None


@dataclass(frozen=True, slots=True)
class Association:
    """2D-3D correspondences of one frame.

    module_ids : (N,) module id of every point (repeated 4x per module for kind "corner")
    image_px : (N, 2) distorted image points [px]
    world_m : (N, 3) plant ENU points (module centres or corners TL, TR, BR, BL) [m]
    kind : "center" or "corner"
    detections : every detection of the frame that passed the structure filters
    anchors : gaps and bench end of the inspected row
    status : "uninitialised", "initialised" (this frame), "tracking", "repaired", "lost"
    """

    frame: int
    t_s: float
    module_ids: tuple[str, ...]
    image_px: np.ndarray
    world_m: np.ndarray
    kind: str
    detections: tuple[AssociatedDetection, ...]
    anchors: FrameAnchors
    status: str
    timings_ms: dict = field(default_factory=dict)

    @property
    def n_modules(self) -> int:
        return len(set(self.module_ids))


def pnp_residual_px(cam: CameraModel, image_px: np.ndarray, world_m: np.ndarray) -> float:
    """RMS reprojection error [px] of the SQPnP pose of the correspondences (inf if < 6 points)."""
    import cv2

    if len(image_px) < 6:
        return float("inf")
    w = np.asarray(world_m, np.float64).reshape(-1, 1, 3)
    i = np.asarray(image_px, np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(w, i, cam.k, cam.dist_array, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return float("inf")
    rvec, tvec = cv2.solvePnPRefineLM(w, i, cam.k, cam.dist_array, rvec, tvec)
    proj, _ = cv2.projectPoints(w, rvec, tvec, cam.k, cam.dist_array)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - i.reshape(-1, 2)) ** 2, axis=1))))


def _gray_frame(image: np.ndarray | None) -> np.ndarray | None:
    """The frame as 8-bit grey (BGR converted once; grey passed through; None stays None)."""
    if image is None or image.ndim == 2:
        return image
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


class RowChain:
    """The columns of one row in order: chain index k -> (bench, col), metric positions."""

    def __init__(self, plant: Plant, row: int) -> None:
        benches = plant.benches(row)
        if not benches:
            raise ValueError(f"row {row} is not in the plant")
        self.row = row
        self.n_lines = max(b.n_lines for b in benches)
        self.bench_of: list[int] = []
        self.col_of: list[int] = []
        self.grid_cols: list[np.ndarray] = []  # per k: (n_lines,) plant module index or -1
        for b in benches:
            for c in range(b.n_cols):
                self.bench_of.append(b.bench)
                self.col_of.append(c)
                col = -np.ones(self.n_lines, int)
                col[:b.n_lines] = b.grid[:, c]
                self.grid_cols.append(col)
        self.k_of = {(b, c): k for k, (b, c) in enumerate(zip(self.bench_of, self.col_of))}
        axis = plant.row_axis(row)
        centres = []
        widths = []
        for col in self.grid_cols:
            idx = col[col >= 0]
            centres.append(plant.centers_m[idx].mean(axis=0))
            widths.append(np.mean([plant.modules[i].width_m for i in idx]))
        self.x_m = np.array(centres) @ axis
        self.width_m = float(np.median(widths))
        self._x_list = [float(x) for x in self.x_m]  # plain floats: `best_step` runs per spacing
        self.boundaries = {k for k in range(len(self.bench_of) - 1) if self.bench_of[k] != self.bench_of[k + 1]}
        steps = [self.step_ratio(k, 1, 1) for k in range(len(self.bench_of) - 1) if k not in self.boundaries]
        self.pitch_ratio = float(np.median(steps)) if steps else 1.0  # model joint step [module widths]
        self.plant = plant

    def __len__(self) -> int:
        return len(self.bench_of)

    def module_index(self, line: int, k: int) -> int:
        if not (0 <= k < len(self)) or not (0 <= line < self.n_lines):
            return -1
        return int(self.grid_cols[k][line])

    def step_ratio(self, k: int, n: int, sgn: int) -> float:
        """Model spacing from column k to k + sgn*n, in module widths (inf outside the row)."""
        j = k + sgn * n
        if not (0 <= j < len(self)) or not (0 <= k < len(self)):
            return float("inf")
        return abs(self.x_m[j] - self.x_m[k]) / self.width_m

    def best_step(self, r: float, k: int, sgn: int) -> int:
        """Columns n (>= 1) whose model spacing from column k best explains the width ratio r;
        up to round(r) + 2 columns, so a weak detector's long holes are bridged (beyond the row:
        the plain pitch 1.02, penalised by 0.5). Same arithmetic as `step_ratio`, in plain floats
        (it runs once per spacing and seed, ~100 times a frame)."""
        x, wd, n_k = self._x_list, self.width_m, len(self._x_list)
        inside = 0 <= k < n_k
        xk = x[k] if inside else 0.0
        best, err = 1, float("inf")
        for n in range(1, max(4, int(round(r)) + 2) + 1):
            if inside:
                j = k + sgn * n
                e = abs(abs(x[j] - xk) / wd - r) if 0 <= j < n_k else abs(n * 1.02 - r) + 0.5
            else:
                e = abs(n * 1.0 - r)
            if e < err:
                best, err = n, e
        return best


def pitch_steps(t_px: np.ndarray, ratios: np.ndarray, kinds: Sequence[str], model_joint: float,
                min_joints: int = 3, tol: float = 0.15) -> np.ndarray:
    """The spacings of one line in the model's units (module widths), counted in the line's own
    pitch instead of the two boxes' widths.

    The paper's ratio (centre distance / mean width of the two boxes) is exact for a joint but
    biased for a long hole: a detector's boxes are not as wide as the modules (RGB U-Net on PPA2:
    a joint measures 0.95 of the model's 1.02 widths), the two boxes' widths are noisy (+-5 %), and
    in an oblique view the pitch shrinks along the hole. A hole of n missed modules then measures
    0.89-1.06 x n (p10-p90) and from n ~ 5 on is counted a column short (ppa2 seed 2: the bottom
    line under the sun reflection, 5-7 missed modules, 30 of 110 such spacings off by > 0.5 pitch).
    Here the centre-to-centre pitch p(t) is fitted as a line over the along-line coordinate t from
    the line's joints (least squares, refitted once without joints farther than `tol` from the
    fit), and a non-joint spacing between joints counts integral dt / p(t) = ln(p(t_b) / p(t_a)) / p'
    pitches, times `model_joint` (the model's joint step in widths): 3 of those 110 off; beyond the
    joints the fit extrapolates, up to as far as the joints span. A spacing farther out (or where
    the fitted pitch is <= 0) keeps its ratio times model_joint / the joints' median ratio (the
    detector's box scale; 5 of 110 off where used everywhere: the far boxes of an oblique view are
    narrower than the pitch says). Joints keep their ratio; a line with fewer than `min_joints`
    joints keeps all.

    Parameters
    ----------
    t_px : (N,) along-line coordinates of the members, in flight order [px]
    ratios : (N - 1,) `Spacing.ratio` of each consecutive pair [-]
    kinds : (N - 1,) `Spacing.kind` of each pair
    model_joint : the model's joint step in module widths (`RowChain.pitch_ratio`) [-]
    """
    t = np.asarray(t_px, float)
    r = np.asarray(ratios, float)
    jo = np.flatnonzero(np.asarray(kinds, dtype=object) == "joint")
    if len(jo) < min_joints or len(jo) == len(r):
        return r
    d = np.diff(t)
    tm = 0.5 * (t[:-1] + t[1:])
    use = jo
    for it in range(3):
        a = np.stack([np.ones(len(use)), tm[use]], axis=1)
        (p0, dp), *_ = np.linalg.lstsq(a, d[use], rcond=None)
        fit = p0 + dp * tm[jo]
        keep = jo[np.abs(d[jo] - fit) <= tol * np.abs(fit)]
        if it == 2 or len(keep) < min_joints or np.array_equal(keep, use):
            break
        use = keep
    pa, pb = p0 + dp * t[:-1], p0 + dp * t[1:]
    ok = (pa > 0) & (pb > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        if abs(dp) * float(np.ptp(t)) < 1e-6 * abs(p0):
            n = d / pa
        else:
            n = np.log(pb / pa) / dp
    out = r.copy()
    other = np.ones(len(r), bool)
    other[jo] = False
    # the fit is trusted up to as far beyond its joints as the joints span: farther, it extrapolates
    # the slope of a few joints (3 joints, a far side of one module at the image border: 9 pitches
    # counted 11), and the ratio there keeps the boxes' own scale, calibrated by the joints
    lo, hi = float(t[use.min()]), float(t[use.max() + 1])
    beyond = np.maximum(t[1:] - hi, lo - t[:-1])
    fitted = ok & (beyond <= hi - lo)
    scale = model_joint / max(float(np.median(r[use])), 1e-6)
    out[other & fitted] = n[other & fitted] * model_joint
    out[other & ~fitted] = r[other & ~fitted] * scale
    return out


def _sweep(ratios: np.ndarray, seed_i: int, seed_k: int, chain: RowChain, sgn: int) -> np.ndarray:
    """Chain index of every member of a line from one seed, explaining each spacing by the model."""
    n = len(ratios) + 1
    rs = [float(r) for r in ratios]
    k = [-10**6] * n
    k[seed_i] = int(seed_k)
    step = chain.best_step
    for i in range(seed_i, n - 1):  # forward along the flight
        k[i + 1] = k[i] + sgn * step(rs[i], k[i], sgn)
    for i in range(seed_i, 0, -1):  # backward
        k[i - 1] = k[i] - sgn * step(rs[i - 1], k[i], -sgn)
    return np.array(k, int)


class Associator:
    """Associates detections of the inspected row with plant module ids across frames."""

    def __init__(self, plant: Plant, cam: CameraModel, row: int, params: AssociationParams = AssociationParams(),
                 structure_params: StructureParams = StructureParams(), anchor_params: AnchorParams = AnchorParams(),
                 tracker_params: TrackerParams = TrackerParams()) -> None:
        if params.direction not in (1, -1):
            raise ValueError(f"direction = {params.direction} must be +1 or -1")
        if params.init not in ("end", "gap", "any", "none"):
            raise ValueError(f"init = {params.init!r} must be 'end', 'gap', 'any' or 'none'")
        if params.step_measure not in ("pitch", "width"):
            raise ValueError(f"step_measure = {params.step_measure!r} must be 'pitch' or 'width'")
        if params.kind not in ("auto", "center", "corner"):
            raise ValueError(f"kind = {params.kind!r} must be 'auto', 'center' or 'corner'")
        self.plant, self.cam, self.row, self.p = plant, cam, row, params
        self.sp, self.ap = structure_params, anchor_params
        self.chain = RowChain(plant, row)
        self.tracker = ModuleTracker(tracker_params)
        self.track_k: dict[int, tuple[int, int]] = {}  # track id -> (line, chain k)
        self.initialised = False
        self._lost = 0
        self.n_repairs = 0

    # ------------------------------------------------------------------ helpers
    def shift_ids(self, delta_cols: int) -> None:
        """Shift every identified track by delta columns along the row (operator correction;
        the tests use it to inject a wrong association)."""
        self.track_k = {t: (l, k + delta_cols) for t, (l, k) in self.track_k.items()}

    def _col_dir(self, pose: Pose | None) -> np.ndarray:
        if pose is not None:
            bs = self.plant.benches(self.row)
            a, b = bs[0].left_end_m, bs[-1].right_end_m
            mid = self._nearest_row_point(pose)
            ax = (b - a) / np.linalg.norm(b - a)
            uv, depth = project_points(self.cam, pose, np.array([mid, mid + ax]))
            if (depth > 0).all():
                d = uv[1] - uv[0]
                if np.linalg.norm(d) > 1e-6:
                    return d / np.linalg.norm(d)
        d = np.asarray(self.p.col_dir_px, float)
        return d / np.linalg.norm(d)

    def _nearest_row_point(self, pose: Pose) -> np.ndarray:
        bs = self.plant.benches(self.row)
        a, b = bs[0].left_end_m, bs[-1].right_end_m
        ax = b - a
        fwd = pose.r_world_from_cam[:, 2]
        # point of the row axis closest to the optical axis ray
        w0 = a - pose.position_m
        aa, bb, cc = ax @ ax, ax @ fwd, fwd @ fwd
        dd, ee = ax @ w0, fwd @ w0
        den = aa * cc - bb * bb
        s = (bb * ee - cc * dd) / den if abs(den) > 1e-12 else 0.5
        return a + np.clip(s, 0.0, 1.0) * ax

    def _choose_group(self, s: Structure, track_of: np.ndarray, pose: Pose | None) -> int | None:
        if not s.rows:
            return None
        if self.initialised:
            votes = [sum(1 for li in g for m in s.lines[li].members if int(track_of[m]) in self.track_k) for g in s.rows]
            if max(votes) > 0:
                return int(np.argmax(votes))
            return None
        best = self._candidate_groups(s, pose)
        return best[0][0] if best and best[0][1] else None

    def _candidate_groups(self, s: Structure, pose: Pose | None) -> list[tuple[int, bool]]:
        """Row groups that may be the inspected row before initialisation, nearest first, each
        with whether it is the nearest of all groups (the image rule's choice).

        Without a predicted pose: the group nearest the image centre, if it shows all the row's
        lines. With one: every group showing all lines, by distance (across the lines) from where
        the pose projects the row; `_row_ratio` then checks them by the PnP pose. The nearest
        alone is not enough: a height or cross-row error of the model (0.5-2 m, DESIGN.md) plus
        GNSS, seen at a shallow view angle, moves the projection by more than half the image
        pitch of the rows (ppa2-thermal seed 9090: ~100 px of a 150 px pitch)."""
        if not s.rows:
            return []
        if pose is not None:
            uv, depth = project_points(self.cam, pose, self._nearest_row_point(pose)[None])
            target = uv[0] if depth[0] > 0 else np.array([self.cam.cx, self.cam.cy])
        else:
            target = np.array([self.cam.cx, self.cam.cy])

        def dist(gi):
            pts = np.array([s.centers_u_px[m] for li in s.rows[gi] for m in s.lines[li].members])
            nrm = s.lines[s.rows[gi][0]].direction
            nrm = np.array([-nrm[1], nrm[0]])
            return abs((pts.mean(axis=0) - target) @ nrm)

        order = sorted(range(len(s.rows)), key=dist)
        if pose is None:
            order = order[:1]
        return [(gi, i == 0) for i, gi in enumerate(order) if len(s.rows[gi]) == self.chain.n_lines]

    def _row_ratio(self, s: Structure, k_of: dict, pose: Pose) -> float | None:
        """How far the predicted pose is from the camera if the tentatively associated group is the
        inspected row, relative to the nearest alternative (another model row's ids): < 1 when the
        inspected row fits better.

        The rows are near-copies of each other: ids of row r put on the modules of row r' give an
        equally good PnP fit, with the camera moved by the offset of the two rows. So the frame's
        PnP pose, moved by each model row's offset from the inspected row, is compared with the
        predicted (GNSS + model) pose, in the plane across the row axis (the along-row error and
        the rows' stagger do not tell rows apart). Unlike the image distance of
        `_candidate_groups`, this sees a range error in the modules' size.

        None when the frame gives no PnP pose (fewer than 6 points or a poor fit) or the plant has
        one row. The pose is fitted to the module centres of two or more lines; to the corners
        where one line is associated: one line's centres are collinear and their PnP pose can be
        a mirror one (ppa2-thermal seed 9090 frame 117: a camera 20 m below the ground). Corners
        of CNN rectangles are less exact than centres (box erosion), so they are only the fallback."""
        fp = self._frame_pose(s, k_of, corners=len({l for l, _ in k_of.values()}) < 2)
        if fp is None or len(self.plant.row_ids()) < 2:
            return None
        a0 = self.plant.benches(self.row)[0].left_end_m
        ax = self.plant.row_axis(self.row)
        errs = {}
        for r in self.plant.row_ids():
            e = fp.position_m + self.plant.benches(r)[0].left_end_m - a0 - pose.position_m
            errs[r] = float(np.linalg.norm(e - (e @ ax) * ax))
        other = min(e for r, e in errs.items() if r != self.row)
        return errs[self.row] / max(other, 1e-6)

    def _line_map(self, s: Structure, group: tuple[int, ...], track_of: np.ndarray) -> dict[int, int]:
        """Structure line -> row line (top -> bottom; by identified tracks when lines are missing)."""
        if len(group) == self.chain.n_lines:
            return {li: j for j, li in enumerate(group)}
        out = {}
        for li in group:
            ls = [self.track_k[int(track_of[m])][0] for m in s.lines[li].members if int(track_of[m]) in self.track_k]
            if ls:
                out[li] = int(np.bincount(ls).argmax())
        return out

    def _assign_line(self, s: Structure, li: int, seeds: list[tuple[int, int]], track_of: np.ndarray,
                     ages: dict[int, int]) -> np.ndarray | None:
        """Chain index per member of line li from the best-agreeing seed (member index, k).

        Holes and gaps are measured in the line's own pitch (`pitch_steps`, `step_measure`), so a
        long hole is counted in the model's columns and not in the detector's box widths."""
        ln = s.lines[li]
        ratios = np.array([sp.ratio for sp in ln.spacings], float)
        if self.p.step_measure == "pitch" and len(ratios):
            ratios = pitch_steps(ln.t_px, ratios, [sp.kind for sp in ln.spacings], self.chain.pitch_ratio)
        sgn = self.p.direction
        best, best_score = None, -1.0
        for i, k in seeds:
            ks = _sweep(ratios, i, k, self.chain, sgn)
            agree = sum(1 for j, kj in seeds if ks[j] == kj)
            score = agree + 1e-3 * ages.get(int(track_of[ln.members[i]]), 0)
            if score > best_score:
                best, best_score = ks, score
        return best

    def _points(self, dets: list[AssociatedDetection], kind: str) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        ids, img, wld = [], [], []
        for a in dets:
            if a.module_id is None:
                continue
            mi = self.plant.index(a.module_id)
            if kind == "corner":
                ids += [a.module_id] * 4
                img.append(np.asarray(a.detection.corners_px, float).reshape(4, 2))
                wld.append(self.plant.corners_m[mi])
            else:
                ids.append(a.module_id)
                img.append(np.asarray(a.detection.center_px, float).reshape(1, 2))
                wld.append(self.plant.centers_m[mi][None])
        if not img:
            return (), np.zeros((0, 2)), np.zeros((0, 3))
        return tuple(ids), np.concatenate(img), np.concatenate(wld)

    # ------------------------------------------------------------------ main
    def update(self, frame: int, t_s: float, detections: Detections | Sequence[ModuleDetection],
               image: np.ndarray | None = None, predicted_pose: Pose | None = None) -> Association:
        """Associate one frame.

        Parameters
        ----------
        frame, t_s : frame number and time [s]
        detections : the detector's output for this frame (distorted px)
        image : the frame (gap/end histograms and LK flow); None falls back to spacing only
        predicted_pose : T_world_from_cam predicted from GNSS/Kalman (optional): picks the row
            group and the gap at initialisation and the image direction of the columns
        """
        import time

        t0 = time.perf_counter()
        dets = list(detections.modules) if isinstance(detections, Detections) else list(detections)
        sgn = self.p.direction
        flight_dir = sgn * self._col_dir(predicted_pose)
        s = infer_structure(dets, self.cam, flight_dir, self.sp)
        t1 = time.perf_counter()
        gray = _gray_frame(image)  # one conversion per frame, shared by anchors and tracking
        anchors = detect_anchors(s, gray, self.cam.width, self.cam.height, self.ap)
        t2 = time.perf_counter()
        tracks = self.tracker.update(gray, s.detections)
        t3 = time.perf_counter()
        track_of = np.full(len(s.detections), -1, int)
        ages: dict[int, int] = {}
        for tr in tracks:
            if tr.detection_index >= 0:
                track_of[tr.detection_index] = tr.track_id
                ages[tr.track_id] = tr.age
        status = "tracking" if self.initialised else "uninitialised"
        if self.initialised:
            group_i = self._choose_group(s, track_of, predicted_pose)
            candidates = [] if group_i is None else [(group_i, True)]
        else:
            candidates = self._candidate_groups(s, predicted_pose)
            group_i = candidates[0][0] if candidates else None
        k_of: dict[int, tuple[int, int]] = {}  # structure detection index -> (row line, chain k)
        bench_end = False
        for gi, nearest in candidates:
            # before initialisation each candidate group is tried, nearest first, until one passes
            # the row check (only the nearest may initialise where the frame gives no PnP pose)
            group_i, k_of, bench_end = gi, {}, False
            group = s.rows[group_i]
            lmap = self._line_map(s, group, track_of)
            seeds_by_line: dict[int, list[tuple[int, int]]] = {li: [] for li in lmap}
            if self.initialised:
                for li in lmap:
                    for i, m in enumerate(s.lines[li].members):
                        t = int(track_of[m])
                        if t in self.track_k and self.track_k[t][0] == lmap[li]:
                            seeds_by_line[li].append((i, self.track_k[t][1]))
                if any(seeds_by_line.values()) and not all(seeds_by_line.values()):
                    # a line without a tracked module (it left the view long enough for its tracks
                    # to die, or all its tracks were lost) is seeded from a tracked line one module
                    # height across, as at a gap initialisation; without this the row was flown
                    # on one line to its end
                    seeds_by_line = _seed_lines_across(s, group_i, seeds_by_line)
            else:
                seeds_by_line = self._init_seeds(s, group_i, lmap, anchors, predicted_pose)
                if any(seeds_by_line.values()):
                    status = "initialised"
            for li, seeds in seeds_by_line.items():
                if not seeds:
                    continue
                ks = self._assign_line(s, li, seeds, track_of, ages)
                for i, m in enumerate(s.lines[li].members):
                    if self.chain.module_index(lmap[li], int(ks[i])) >= 0:
                        k_of[m] = (lmap[li], int(ks[i]))
            if not self.initialised and k_of and predicted_pose is not None:
                # row check: the nearest group (the image rule) is refused where the PnP pose says
                # by `row_check_margin` that it is another row; a farther group is taken only
                # where it says so by the same margin that it is this one
                ratio = self._row_ratio(s, k_of, predicted_pose)
                m = self.p.row_check_margin
                refused = (ratio is not None and ratio > m) if nearest else (ratio is None or ratio > 1.0 / m)
                if refused:
                    k_of, status = {}, "uninitialised"
                    continue
            # re-check at gaps
            if k_of:
                delta = self._line_shifts(self._gap_check(s, group_i, anchors, k_of))
                if any(delta.values()):
                    cur = self._residual(s, k_of, 0)
                    new = self._residual(s, k_of, delta)
                    if new <= self.p.repair_residual_gain * cur or not np.isfinite(cur):
                        k_of = {m: (l, k + delta[l]) for m, (l, k) in k_of.items()
                                if self.chain.module_index(l, k + delta[l]) >= 0}
                        self.track_k = {t: (l, k + delta.get(l, 0)) for t, (l, k) in self.track_k.items()}
                        self.n_repairs += 1
                        status = "repaired"
                fixed = self._split_repair(s, group_i, anchors, k_of)
                if fixed is not None:
                    k_of = fixed
                    self.n_repairs += 1
                    status = "repaired"
            for e in anchors.ends:
                if e.row_group != group_i:
                    continue
                ks = [k_of.get(s.lines[li].members[i], (0, None))[1] for li, i in e.members]
                if any(k in (0, len(self.chain) - 1) for k in ks if k is not None):
                    bench_end = True
            if k_of:
                break
        else:
            group_i = candidates[0][0] if candidates else None  # none initialised: the nearest full group
        if k_of:
            self._lost = 0
            if not self.initialised:
                self.initialised = True
            for m, lk in k_of.items():
                self.track_k[int(track_of[m])] = lk
        elif self.initialised:
            self._lost += 1
            status = "lost"
            if self._lost > self.p.lost_frames:
                self.initialised = False
                self.track_k = {}
        live = {tr.track_id for tr in tracks}
        self.track_k = {t: v for t, v in self.track_k.items() if t in live}
        assoc = []
        for m, d in enumerate(s.detections):
            if m in k_of:
                l, k = k_of[m]
                mid = self.plant.ids[self.chain.module_index(l, k)]
                assoc.append(AssociatedDetection(d, int(track_of[m]), mid, l, k))
            else:
                assoc.append(AssociatedDetection(d, int(track_of[m]), None, None, None))
        kind = self.p.kind
        if kind == "auto":
            used = [a.detection for a in assoc if a.module_id is not None]
            kind = "corner" if used and all(d.logical_rc is not None for d in used) else "center"
        ids, img, wld = self._points(assoc, kind)
        gaps = self._gap_points(s, group_i, anchors, k_of)
        if group_i is not None and any(g.row_group != group_i for g in anchors.gaps):
            gaps += self._other_row_gaps(s, group_i, anchors, k_of, predicted_pose)
        t4 = time.perf_counter()
        timings = {"structure": (t1 - t0) * 1e3, "anchors": (t2 - t1) * 1e3, "tracking": (t3 - t2) * 1e3,
                   "association": (t4 - t3) * 1e3}
        return Association(frame, float(t_s), ids, img, wld, kind, tuple(assoc),
                           FrameAnchors(tuple(gaps), bench_end, anchors), status, timings)

    def _init_seeds(self, s: Structure, gi: int, lmap: dict[int, int], anchors: Anchors,
                    pose: Pose | None) -> dict[int, list[tuple[int, int]]]:
        seeds: dict[int, list[tuple[int, int]]] = {li: [] for li in lmap}
        sgn = self.p.direction
        n = len(self.chain)
        if len(lmap) != self.chain.n_lines:
            return seeds
        if self.p.init in ("end", "any"):
            for e in anchors.ends:
                if e.row_group != gi:
                    continue
                k = (0 if sgn > 0 else n - 1) if e.side == "start" else (n - 1 if sgn > 0 else 0)
                if pose is not None and not self._end_consistent(s, e, k, pose):
                    continue
                for li, i in e.members:
                    if li in seeds:
                        seeds[li].append((i, k))
                return seeds
        if self.p.init in ("gap", "any") and pose is not None:
            gaps = [g for g in anchors.gaps if g.row_group == gi]
            model = self.plant.bench_gaps(self.row)
            # a pair that spans the gap AND a missed module next to it: one of its two modules is a
            # column further from the gap than the pair says, so it must not seed ids. Told apart
            # from a plain (possibly wide) bench gap by its spacing against the model's.
            ratio_of = {(c.line, c.a): c.ratio_med for c in s.gap_candidates}
            normal_step = float(np.median(np.diff(np.sort(self.chain.x_m)))) / self.chain.width_m
            if gaps and model:
                uv, depth = project_points(self.cam, pose, np.array([g.center_m for g in model]))
                for g in gaps:
                    d = np.linalg.norm(uv - np.asarray(g.point_px), axis=1)
                    d[depth <= 0] = np.inf
                    j = int(np.argmin(d))
                    if not np.isfinite(d[j]):
                        continue
                    # reject when two model gaps are about equally near (ambiguous)
                    if len(d) > 1 and np.sort(d)[1] < 2.0 * d[j]:
                        continue
                    # and when the nearest is farther along the row than the GNSS + model budget,
                    # as for a bench end (`_end_consistent`): a missed module inside a bench can
                    # pass as a gap, and the nearest model gap is then a bench away (ppa2-thermal
                    # seed 5151 frame 78: 10 m, ids 11 columns off for the rest of the flight)
                    li0, a0, b0 = g.pairs[0]
                    along = s.lines[li0].direction
                    w = float(np.median(s.extents_px[[s.lines[li0].members[a0], s.lines[li0].members[b0]], 0]))
                    off_cols = abs(float((uv[j] - np.asarray(g.point_px)) @ along)) / max(w, 1e-6)
                    if off_cols * self.chain.width_m > self.p.init_max_offset_m:
                        continue
                    mg = model[j]
                    ka = self.chain.k_of[(mg.bench_a, self.plant.bench(self.row, mg.bench_a).n_cols - 1)]
                    kb = ka + 1
                    exp_gap = self.chain.step_ratio(ka, 1, 1) / normal_step  # in plain pitches

                    def spans_a_miss(li: int, a: int) -> bool:
                        r = ratio_of.get((li, a))
                        return r is not None and abs(r - (exp_gap + 1.0)) < abs(r - exp_gap)

                    narrow = [(li, a, b) for li, a, b in g.pairs if li in seeds and not spans_a_miss(li, a)]
                    if not narrow:
                        continue
                    for li, a, b in narrow:
                        seeds[li] += [(a, ka), (b, kb)] if sgn > 0 else [(a, kb), (b, ka)]
                    return _seed_lines_across(s, gi, seeds)
        return seeds

    def _end_consistent(self, s: Structure, e, k: int, pose: Pose) -> bool:
        """Whether a detected row end agrees with the model end column k projected with the
        predicted (GNSS/Kalman) pose: within `init_max_offset_m` along the row, converted to
        image columns with the end modules' own pitch. A weak detector's first detection of a
        line looks like an end (nothing detected beyond it); the model says where the end is."""
        idx = [self.chain.module_index(l, k) for l in range(self.chain.n_lines)]
        idx = [i for i in idx if i >= 0]
        uv, depth = project_points(self.cam, pose, self.plant.centers_m[idx])
        if not (depth > 0).all():
            return False
        det = np.array([s.detections[s.lines[li].members[i]].center_px for li, i in e.members], float)
        w = float(np.median([s.extents_px[s.lines[li].members[i], 0] for li, i in e.members]))
        off_cols = abs(float((det.mean(axis=0) - uv.mean(axis=0)) @ s.lines[e.members[0][0]].direction)) / max(w, 1e-6)
        return off_cols * self.chain.width_m <= self.p.init_max_offset_m

    def _gap_check(self, s: Structure, gi: int, anchors: Anchors, k_of: dict) -> dict[int, int]:
        """Shift (columns) that moves the confirmed gaps onto model bench boundaries, per row line
        seen at a gap ({} or zeros if fine; the most frequent shift of that line's pairs).

        Per line, because one line can go off alone: a false box on the ground of a gap, entering
        the view before the gap is confirmed, takes the first column of the next bench in its line
        only (ppa2-thermal seeds 3131 / 4242: the top line one column ahead, the bottom line right);
        pooling both lines' shifts then tied and no repair passed the residual test."""
        deltas: dict[int, list[int]] = {}
        for g in anchors.gaps:
            if g.row_group != gi:
                continue
            for li, a, b in g.pairs:
                ma, mb = s.lines[li].members[a], s.lines[li].members[b]
                if ma not in k_of or mb not in k_of:
                    continue
                (la, ka), kb = k_of[ma], k_of[mb][1]
                lo = min(ka, kb)
                if abs(kb - ka) == 1 and lo in self.chain.boundaries:
                    deltas.setdefault(la, []).append(0)
                    continue
                if abs(kb - ka) != 1 or not self.chain.boundaries:
                    continue
                bnd = min(self.chain.boundaries, key=lambda x: abs(x - lo))
                d = bnd - lo
                if abs(d) <= self.p.max_shift:
                    deltas.setdefault(la, []).append(d)
        out = {}
        for line, ds in deltas.items():
            vals, counts = np.unique(ds, return_counts=True)
            out[line] = int(vals[np.argmax(counts)])
        return out

    def _split_repair(self, s: Structure, gi: int, anchors: Anchors, k_of: dict) -> dict | None:
        """k_of with one side of one line moved by a column where a confirmed gap's pair of that
        line is two columns apart with one of them at a bench boundary (None if no such pair, or
        the PnP residual does not confirm the move by `repair_residual_gain`).

        How it arises: a false box on the ground of a gap, in view before the gap is confirmed,
        takes the first column of the next bench in its line, so that line's modules beyond it
        are tracked one column ahead (ppa2-thermal seeds 3131 / 4242). Once the box is dropped
        (`structure` gap fillers), the line spans the gap by two columns, which the spacing model
        reads as a gap plus a missed module, and the modules on both sides keep their ids. The
        confirmed gap says it is a plain gap: either the far side is one column ahead or the
        near side one behind; the residual picks."""
        cur = self._residual(s, k_of, 0)
        if not np.isfinite(cur):
            return None
        best, best_res = None, self.p.repair_residual_gain * cur
        for g in anchors.gaps:
            if g.row_group != gi:
                continue
            for li, a, b in g.pairs:
                ma, mb = s.lines[li].members[a], s.lines[li].members[b]
                if ma not in k_of or mb not in k_of or k_of[ma][0] != k_of[mb][0]:
                    continue
                line = k_of[ma][0]
                lo, hi = sorted((k_of[ma][1], k_of[mb][1]))
                if hi - lo != 2:
                    continue
                moves = []
                if lo in self.chain.boundaries:  # the far side is one column ahead
                    moves.append(lambda k, hi=hi: k - 1 if k >= hi else k)
                if lo + 1 in self.chain.boundaries:  # the near side is one column behind
                    moves.append(lambda k, lo=lo: k + 1 if k <= lo else k)
                for mv in moves:
                    cand = {m: (l, mv(k) if l == line else k) for m, (l, k) in k_of.items()}
                    cand = {m: lk for m, lk in cand.items() if self.chain.module_index(*lk) >= 0}
                    res = self._residual(s, cand, 0)
                    if res <= best_res:
                        best, best_res = cand, res
        return best

    def _line_shifts(self, shifts: dict[int, int]) -> dict[int, int]:
        """Shift of every row line from the per-line gap evidence: all lines alike when the lines
        seen at gaps agree (a lone line's evidence moves the row), else each line its own (0 for
        the lines not seen at a gap)."""
        vals = set(shifts.values())
        if len(vals) == 1:
            d = vals.pop()
            return {line: d for line in range(self.chain.n_lines)}
        return {line: shifts.get(line, 0) for line in range(self.chain.n_lines)}

    def _residual(self, s: Structure, k_of: dict, delta: int | dict[int, int]) -> float:
        img, wld = [], []
        for m, (l, k) in k_of.items():
            mi = self.chain.module_index(l, k + (delta if isinstance(delta, int) else delta.get(l, 0)))
            if mi < 0:
                continue
            img.append(s.detections[m].center_px)
            wld.append(self.plant.centers_m[mi])
        return pnp_residual_px(self.cam, np.array(img, float), np.array(wld, float))

    def _frame_pose(self, s: Structure, k_of: dict, corners: bool = False) -> Pose | None:
        """SQPnP pose of this frame from the associated module centres, or their 4 corners each
        (None if < 6 points or poor)."""
        import cv2

        if corners:
            img = np.concatenate([np.asarray(s.detections[m].corners_px, float).reshape(4, 2) for m in k_of])
            wld = np.concatenate([self.plant.corners_m[self.chain.module_index(l, k)] for l, k in k_of.values()])
        else:
            img = np.array([s.detections[m].center_px for m in k_of], float)
            wld = np.array([self.plant.centers_m[self.chain.module_index(l, k)] for l, k in k_of.values()], float)
        if len(img) < 6:
            return None
        w, i = wld.reshape(-1, 1, 3), img.reshape(-1, 1, 2)
        ok, rvec, tvec = cv2.solvePnP(w, i, self.cam.k, self.cam.dist_array, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(w, i, self.cam.k, self.cam.dist_array, rvec, tvec)
        proj, _ = cv2.projectPoints(w, rvec, tvec, self.cam.k, self.cam.dist_array)
        if np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))) > 0.25 * float(np.median(s.extents_px[:, 0])):
            return None
        return Pose.from_opencv(rvec, tvec)

    def _other_row_gaps(self, s: Structure, gi: int, anchors: Anchors, k_of: dict,
                        pose: Pose | None) -> list[GapPoint]:
        """Confirmed gaps of the neighbouring rows in view, labelled by the model.

        The gap itself is found visually (anchors); its label is the model bench gap of another
        row whose projection is nearest, with the pose of this frame's inspected-row
        correspondences (else the predicted pose, only when already initialised). A label needs
        the nearest projection within 0.5 module pitches and the second nearest 2x farther.
        Neighbouring rows are never associated module by module (their ids stay None).
        """
        fp = self._frame_pose(s, k_of) if k_of else None
        if fp is None:
            fp = pose if self.initialised else None
        if fp is None:
            return []
        model = [g for g in self.plant.bench_gaps() if g.row != self.row]
        if not model:
            return []
        uv, depth = project_points(self.cam, fp, np.array([g.center_m for g in model]))
        out = []
        for g in anchors.gaps:
            if g.row_group == gi:
                continue
            li, a, b = g.pairs[0]
            w = float(np.median(s.extents_px[[s.lines[li].members[a], s.lines[li].members[b]], 0]))
            d = np.linalg.norm(uv - np.asarray(g.point_px), axis=1)
            d[depth <= 0] = np.inf
            o = np.argsort(d)
            if not np.isfinite(d[o[0]]) or d[o[0]] > 0.5 * w or (len(d) > 1 and d[o[1]] < 2.0 * d[o[0]]):
                continue
            mg = model[int(o[0])]
            if len(s.rows[g.row_group]) != max(b.n_lines for b in self.plant.benches(mg.row)) \
                    or not gap_seen_across(s, g):
                continue  # that row is not seen across the gap in every line (border): not located
            out.append(GapPoint(g.point_px[0], g.point_px[1], mg.row, mg.bench_a, mg.bench_b))
        return out

    def _gap_points(self, s: Structure, gi: int | None, anchors: Anchors, k_of: dict) -> list[GapPoint]:
        """Confirmed gaps of the inspected row labelled by the identified modules either side, at
        the point the model puts between them.

        A pair of a line labels the gap when its two modules are identified on one row line with
        exactly one bench boundary of the model between them. The point of each such pair is on
        the segment between the two facing edges, at the fraction of the model's gap centre
        between the two modules' facing edges (x along the row): the midpoint for a plain pair,
        nearer the far module where the modules next to the gap were missed on that line (ppa2
        seed 2: the bottom line's pair spanned the gap and 3-4 missed modules of the next bench
        in 13 frames, and the anchor's mean of the two lines put the point 28-44 px off, past
        the eval's 25 px). Each line's point is moved along the modules' own height vector to the
        row's mid-height (DESIGN.md: mid-height of the bench), from the row line it was
        identified on, and the lines' points are averaged.
        """
        from inspector.vision.anchors import _facing

        out = []
        half_w = 0.5 * self.chain.width_m
        mid = 0.5 * (self.chain.n_lines - 1)
        for g in anchors.gaps:
            if gi is None or g.row_group != gi:
                continue
            lab, pts = None, []
            for li, a, b in g.pairs:
                ma, mb = s.lines[li].members[a], s.lines[li].members[b]
                if ma not in k_of or mb not in k_of or k_of[ma][0] != k_of[mb][0]:
                    continue
                (line, ka), kb = k_of[ma], k_of[mb][1]
                lo, hi = min(ka, kb), max(ka, kb)
                bnds = [k for k in self.chain.boundaries if lo <= k < hi]
                if hi == lo or len(bnds) != 1:
                    continue
                bnd = bnds[0]
                lab = lab or (self.chain.bench_of[bnd], self.chain.bench_of[bnd + 1])
                along = s.lines[li].direction
                ca = np.asarray(s.detections[ma].corners_px, float)
                cb = np.asarray(s.detections[mb].corners_px, float)
                pa, pb = _facing(ca, along, True).mean(axis=0), _facing(cb, along, False).mean(axis=0)
                sg = 1.0 if kb > ka else -1.0
                xa = self.chain.x_m[ka] + sg * half_w
                xb = self.chain.x_m[kb] - sg * half_w
                xg = 0.5 * (self.chain.x_m[bnd] + self.chain.x_m[bnd + 1])
                lam = float(np.clip((xg - xa) / (xb - xa), 0.0, 1.0)) if abs(xb - xa) > 1e-9 else 0.5
                hv = 0.5 * (_down_vector(ca, along) + _down_vector(cb, along))
                pts.append(pa + lam * (pb - pa) + (mid - line) * hv)
            if lab is None:
                continue
            u, v = np.mean(pts, axis=0)
            out.append(GapPoint(float(u), float(v), self.row, lab[0], lab[1]))
        return out

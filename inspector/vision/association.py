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
   PnP reprojection residual confirms it (an off-by-one association is repaired).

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
from inspector.vision.anchors import AnchorParams, Anchors, detect_anchors, gap_seen_across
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
    init_max_offset_m : a bench end initialises only within this distance along the row of the
        model end projected with the predicted pose (GNSS + model offset budget) [m]."""

    direction: int = 1
    col_dir_px: tuple[float, float] = (1.0, 0.0)
    init: str = "any"
    kind: str = "auto"
    max_shift: int = 3
    lost_frames: int = 10
    repair_residual_gain: float = 0.7
    init_max_offset_m: float = 6.0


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
        # the nearest row group is the inspected row; it must show all its lines to initialise
        best = min(range(len(s.rows)), key=dist)
        return best if len(s.rows[best]) == self.chain.n_lines else None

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
        """Chain index per member of line li from the best-agreeing seed (member index, k)."""
        ln = s.lines[li]
        ratios = np.array([sp.ratio for sp in ln.spacings], float)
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
        group_i = self._choose_group(s, track_of, predicted_pose)
        k_of: dict[int, tuple[int, int]] = {}  # structure detection index -> (row line, chain k)
        bench_end = False
        if group_i is not None:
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
            # re-check at gaps
            if k_of:
                delta = self._gap_check(s, group_i, anchors, k_of)
                if delta:
                    cur = self._residual(s, k_of, 0)
                    new = self._residual(s, k_of, delta)
                    if new <= self.p.repair_residual_gain * cur or not np.isfinite(cur):
                        k_of = {m: (l, k + delta) for m, (l, k) in k_of.items()
                                if self.chain.module_index(l, k + delta) >= 0}
                        self.shift_ids(delta)
                        self.n_repairs += 1
                        status = "repaired"
            for e in anchors.ends:
                if e.row_group != group_i:
                    continue
                ks = [k_of.get(s.lines[li].members[i], (0, None))[1] for li, i in e.members]
                if any(k in (0, len(self.chain) - 1) for k in ks if k is not None):
                    bench_end = True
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

    def _gap_check(self, s: Structure, gi: int, anchors: Anchors, k_of: dict) -> int:
        """Shift (columns) that moves the confirmed gaps onto model bench boundaries (0 if fine)."""
        deltas = []
        for g in anchors.gaps:
            if g.row_group != gi:
                continue
            for li, a, b in g.pairs:
                ma, mb = s.lines[li].members[a], s.lines[li].members[b]
                if ma not in k_of or mb not in k_of:
                    continue
                ka, kb = k_of[ma][1], k_of[mb][1]
                lo = min(ka, kb)
                if abs(kb - ka) == 1 and lo in self.chain.boundaries:
                    deltas.append(0)
                    continue
                if abs(kb - ka) != 1 or not self.chain.boundaries:
                    continue
                bnd = min(self.chain.boundaries, key=lambda x: abs(x - lo))
                d = bnd - lo
                if abs(d) <= self.p.max_shift:
                    deltas.append(d)
        if not deltas:
            return 0
        vals, counts = np.unique(deltas, return_counts=True)
        return int(vals[np.argmax(counts)])

    def _residual(self, s: Structure, k_of: dict, delta: int) -> float:
        img, wld = [], []
        for m, (l, k) in k_of.items():
            mi = self.chain.module_index(l, k + delta)
            if mi < 0:
                continue
            img.append(s.detections[m].center_px)
            wld.append(self.plant.centers_m[mi])
        return pnp_residual_px(self.cam, np.array(img, float), np.array(wld, float))

    def _frame_pose(self, s: Structure, k_of: dict) -> Pose | None:
        """SQPnP pose of this frame from the associated module centres (None if < 6 or poor)."""
        import cv2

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
        out = []
        for g in anchors.gaps:
            if gi is None or g.row_group != gi:
                continue
            lab = None
            for li, a, b in g.pairs:
                ma, mb = s.lines[li].members[a], s.lines[li].members[b]
                if ma in k_of and mb in k_of:
                    lo = min(k_of[ma][1], k_of[mb][1])
                    if lo in self.chain.boundaries and abs(k_of[ma][1] - k_of[mb][1]) == 1:
                        lab = (self.chain.bench_of[lo], self.chain.bench_of[lo + 1])
                        break
            if lab is not None:
                out.append(GapPoint(g.point_px[0], g.point_px[1], self.row, lab[0], lab[1]))
        return out

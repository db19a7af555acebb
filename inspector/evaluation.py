"""Scoring a run against truth: the paper's detection, gap, PnP, Kalman and timing metrics.

Pure functions on arrays and dicts (the run-folder readers live in `inspector.commands.eval`).
The metric names of `metrics.json` are fixed here (`METRIC_FIELDS`) and documented in
docs/localization.md.

Counting rules (the paper's, DESIGN.md "Flight folder"):
* possible module detections = every module listed in truth/visible.csv for a processed frame
  (fully inside the image, not occluded); a detection matches a module when the IoU of its quad
  with the true quad is >= 0.5, one-to-one, greedy by IoU.
* false positives = detections that match no true quad, excluding detections that touch the
  image border (within `border_px`): those are partially visible modules, which visible.csv
  deliberately omits, so they are neither hits nor false alarms.
* possible gaps = every row of truth/gaps.csv for a processed frame; a detected gap point
  matches a true one within `gap_tol_px` (one-to-one, nearest first). The default 25 px is
  below half the smallest module pitch in the replicas (PPA2: ~1.0 m modules at 23 m with
  fx = 1359 px gives a ~60 px pitch, so a candidate between two modules of a line -- the
  typical false gap -- lies >= 30 px from the true gap), and well above the few-pixel error of
  a gap point computed from the two facing module boxes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from inspector.types import rotation_angle_deg

METRIC_FIELDS = ("modules_success", "gaps_success", "pnp_valid", "median_eps_r_px", "kalman_mean_err_m",
                 "kalman_p90_err_m", "pnp_mean_err_m", "orientation_mean_err_deg", "stage_ms")


# --------------------------------------------------------------------------- detection
def quad_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two quads (4, 2) [px] (convex hulls; order-independent)."""
    import cv2

    pa = cv2.convexHull(np.asarray(a, np.float32).reshape(-1, 1, 2))
    pb = cv2.convexHull(np.asarray(b, np.float32).reshape(-1, 1, 2))
    area_a, area_b = float(cv2.contourArea(pa)), float(cv2.contourArea(pb))
    if area_a <= 0 or area_b <= 0:
        return 0.0
    inter, _ = cv2.intersectConvexConvex(pa, pb)
    inter = max(float(inter), 0.0)
    return inter / (area_a + area_b - inter)


@dataclass(frozen=True, slots=True)
class FrameMatch:
    """Matches of one frame: (det index, truth index, IoU) plus the unmatched indices."""

    pairs: tuple[tuple[int, int, float], ...]
    unmatched_det: tuple[int, ...]
    unmatched_truth: tuple[int, ...]


def match_quads(det_quads: np.ndarray, truth_quads: np.ndarray, iou_min: float = 0.5) -> FrameMatch:
    """One-to-one greedy matching of detected to true quads by IoU >= `iou_min`.

    Parameters
    ----------
    det_quads : (M, 4, 2) detected module quads [px]
    truth_quads : (K, 4, 2) true module quads (truth/visible.csv) [px]
    """
    det = np.asarray(det_quads, float).reshape(-1, 4, 2)
    tru = np.asarray(truth_quads, float).reshape(-1, 4, 2)
    if len(det) == 0 or len(tru) == 0:
        return FrameMatch((), tuple(range(len(det))), tuple(range(len(tru))))
    # bounding boxes prune the pairs that cannot overlap
    dmin, dmax = det.min(axis=1), det.max(axis=1)
    tmin, tmax = tru.min(axis=1), tru.max(axis=1)
    overlap = ((dmin[:, None, 0] < tmax[None, :, 0]) & (tmin[None, :, 0] < dmax[:, None, 0])
               & (dmin[:, None, 1] < tmax[None, :, 1]) & (tmin[None, :, 1] < dmax[:, None, 1]))
    cand = [(quad_iou(det[i], tru[j]), i, j) for i, j in zip(*np.nonzero(overlap))]
    cand = sorted((c for c in cand if c[0] >= iou_min), reverse=True)
    used_d, used_t, pairs = set(), set(), []
    for iou, i, j in cand:
        if i in used_d or j in used_t:
            continue
        used_d.add(i)
        used_t.add(j)
        pairs.append((int(i), int(j), float(iou)))
    return FrameMatch(tuple(pairs), tuple(i for i in range(len(det)) if i not in used_d),
                      tuple(j for j in range(len(tru)) if j not in used_t))


def touches_border(quad_px: np.ndarray, width: int, height: int, border_px: float = 2.0) -> bool:
    q = np.asarray(quad_px, float)
    return bool((q[:, 0] < border_px).any() or (q[:, 0] > width - 1 - border_px).any()
                or (q[:, 1] < border_px).any() or (q[:, 1] > height - 1 - border_px).any())


@dataclass(frozen=True, slots=True)
class DetectionScore:
    """Module detection over a run: success = detected / possible (the paper's rate)."""

    frames: int
    possible: int
    detected: int
    false_positives: int
    id_checked: int = 0
    id_correct: int = 0

    @property
    def success(self) -> float:
        return self.detected / self.possible if self.possible else float("nan")

    @property
    def fp_per_frame(self) -> float:
        return self.false_positives / self.frames if self.frames else float("nan")

    @property
    def id_accuracy(self) -> float:
        """Fraction of matched detections carrying a module_id that carry the right one."""
        return self.id_correct / self.id_checked if self.id_checked else float("nan")


def score_detections(frames: Iterable[int], det_quads: Mapping[int, np.ndarray],
                     truth_quads: Mapping[int, np.ndarray], width: int, height: int, *, iou_min: float = 0.5,
                     border_px: float = 2.0, det_ids: Mapping[int, Sequence[str | None]] | None = None,
                     truth_ids: Mapping[int, Sequence[str]] | None = None) -> DetectionScore:
    """Detection success and false positives over the processed `frames`.

    det_ids / truth_ids (optional) also score the association: a matched detection with a
    non-null module_id is correct when it equals the matched true module's id.
    """
    n_frames = possible = detected = fp = checked = correct = 0
    for f in frames:
        n_frames += 1
        d = np.asarray(det_quads.get(f, np.zeros((0, 4, 2))), float).reshape(-1, 4, 2)
        t = np.asarray(truth_quads.get(f, np.zeros((0, 4, 2))), float).reshape(-1, 4, 2)
        m = match_quads(d, t, iou_min)
        possible += len(t)
        detected += len(m.pairs)
        fp += sum(1 for i in m.unmatched_det if not touches_border(d[i], width, height, border_px))
        if det_ids is not None and truth_ids is not None:
            di, ti = det_ids.get(f, ()), truth_ids.get(f, ())
            for i, j, _ in m.pairs:
                if i < len(di) and di[i] is not None:
                    checked += 1
                    correct += int(di[i] == ti[j])
    return DetectionScore(n_frames, possible, detected, fp, checked, correct)


@dataclass(frozen=True, slots=True)
class GapScore:
    frames: int
    possible: int
    detected: int
    false_positives: int

    @property
    def success(self) -> float:
        return self.detected / self.possible if self.possible else float("nan")



def match_points(d: np.ndarray, t: np.ndarray, tol_px: float) -> tuple[set[int], set[int]]:
    """One-to-one nearest-first matching of detected points d (N, 2) to true points t (M, 2)
    within tol_px; returns (matched indices of d, matched indices of t)."""
    used_d: set[int] = set()
    used_t: set[int] = set()
    if not len(d) or not len(t):
        return used_d, used_t
    dist = np.linalg.norm(d[:, None, :] - t[None, :, :], axis=2)
    for flat in np.argsort(dist, axis=None):
        i, j = divmod(int(flat), len(t))
        if dist[i, j] > tol_px:
            break
        if i in used_d or j in used_t:
            continue
        used_d.add(i)
        used_t.add(j)
    return used_d, used_t

def score_gaps(frames: Iterable[int], det_gaps: Mapping[int, np.ndarray], truth_gaps: Mapping[int, np.ndarray],
               tol_px: float = 25.0) -> GapScore:
    """Bench-gap detection: a detected gap point within `tol_px` of a true one (one-to-one)."""
    n_frames = possible = detected = fp = 0
    for f in frames:
        n_frames += 1
        d = np.asarray(det_gaps.get(f, np.zeros((0, 2))), float).reshape(-1, 2)
        t = np.asarray(truth_gaps.get(f, np.zeros((0, 2))), float).reshape(-1, 2)
        possible += len(t)
        used_d, used_t = match_points(d, t, tol_px)
        detected += len(used_t)
        fp += len(d) - len(used_d)
    return GapScore(n_frames, possible, detected, fp)


# --------------------------------------------------------------------------- localization
def position_errors_m(est: Mapping[int, np.ndarray], truth: Mapping[int, np.ndarray]) -> np.ndarray:
    """||p_est - p_true|| for the frames present in both [m] (sorted by frame)."""
    common = sorted(set(est) & set(truth))
    return np.array([np.linalg.norm(np.asarray(est[f]) - np.asarray(truth[f])) for f in common], float)


def orientation_errors_deg(est: Mapping[int, np.ndarray], truth: Mapping[int, np.ndarray]) -> np.ndarray:
    """Angular distance of the rotations R_world_from_cam, for the frames in both [deg]."""
    common = sorted(set(est) & set(truth))
    return np.array([rotation_angle_deg(est[f], truth[f]) for f in common], float)


def _mean(x) -> float:
    x = np.asarray(x, float)
    return float(np.mean(x)) if x.size else float("nan")


def _pct(x, q: float) -> float:
    x = np.asarray(x, float)
    return float(np.percentile(x, q)) if x.size else float("nan")


@dataclass(frozen=True, slots=True)
class PnPSummary:
    """The paper's Table 4 columns (fractions of processed frames / of valid PnP)."""

    frames: int
    valid: int  # frames with a PnP pose
    median_eps_r_px: float
    eps_r_below_th_r: float  # fraction of valid PnP with eps_r <= th_r
    eps_d_below_th_d: float  # fraction of valid PnP with eps_d <= th_d
    mean_eps_d_m: float

    @property
    def valid_fraction(self) -> float:
        return self.valid / self.frames if self.frames else float("nan")


def summarize_pnp(eps_r_px: Sequence[float], th_r_px: Sequence[float], eps_d_m: Sequence[float],
                  th_d_m: float = 10.0) -> PnPSummary:
    """Per processed frame: eps_r (nan = no PnP), the th_r in force, eps_d (nan = unknown)."""
    e = np.asarray(eps_r_px, float)
    th = np.asarray(th_r_px, float)
    d = np.asarray(eps_d_m, float)
    ok = np.isfinite(e)
    n_ok = int(ok.sum())
    below_r = np.where(np.isfinite(th[ok]), e[ok] <= th[ok], True) if n_ok else np.zeros(0, bool)
    dk = d[ok]
    known = np.isfinite(dk)
    return PnPSummary(len(e), n_ok, float(np.median(e[ok])) if n_ok else float("nan"),
                      float(below_r.mean()) if n_ok else float("nan"),
                      float(np.mean(dk[known] <= th_d_m)) if known.any() else float("nan"),
                      _mean(dk[known]))


def stage_stats_ms(timings: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Per stage median and p95 [ms] over frames (stages missing in a frame are skipped)."""
    stages: dict[str, list[float]] = {}
    for t in timings:
        for k, v in t.items():
            if v is not None and np.isfinite(v):
                stages.setdefault(k, []).append(float(v))
    return {k: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "n": len(v)}
            for k, v in sorted(stages.items())}


def compute_metrics(*, detection: DetectionScore | None, gaps: GapScore | None, pnp: PnPSummary,
                    kalman_err_m: np.ndarray | None, pnp_err_m: np.ndarray | None,
                    orientation_err_deg: np.ndarray | None, stage_ms: dict) -> dict:
    """The metrics.json document: the stable fields of METRIC_FIELDS plus documented extras."""
    kal = np.asarray(kalman_err_m if kalman_err_m is not None else [], float)
    pe = np.asarray(pnp_err_m if pnp_err_m is not None else [], float)
    ori = np.asarray(orientation_err_deg if orientation_err_deg is not None else [], float)
    m = {
        "modules_success": detection.success if detection else float("nan"),
        "gaps_success": gaps.success if gaps else float("nan"),
        "pnp_valid": pnp.valid_fraction,
        "median_eps_r_px": pnp.median_eps_r_px,
        "kalman_mean_err_m": _mean(kal),
        "kalman_p90_err_m": _pct(kal, 90),
        "pnp_mean_err_m": _mean(pe),
        "orientation_mean_err_deg": _mean(ori),
        "stage_ms": stage_ms,
        # extras (docs/localization.md)
        "frames": pnp.frames,
        "modules_possible": detection.possible if detection else 0,
        "modules_detected": detection.detected if detection else 0,
        "false_positives_per_frame": detection.fp_per_frame if detection else float("nan"),
        "association_id_accuracy": detection.id_accuracy if detection else float("nan"),
        "gaps_possible": gaps.possible if gaps else 0,
        "gaps_detected": gaps.detected if gaps else 0,
        "eps_r_below_th_r": pnp.eps_r_below_th_r,
        "eps_d_below_th_d": pnp.eps_d_below_th_d,
        "mean_eps_d_m": pnp.mean_eps_d_m,
        "kalman_median_err_m": _pct(kal, 50),
        "kalman_max_err_m": float(kal.max()) if kal.size else float("nan"),
        "pnp_p90_err_m": _pct(pe, 90),
        "orientation_p90_err_deg": _pct(ori, 90),
    }
    return m


def json_safe(obj):
    """NaN/inf -> None recursively, so metrics.json is strict JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


__all__ = ["METRIC_FIELDS", "quad_iou", "match_quads", "FrameMatch", "score_detections", "DetectionScore",
           "score_gaps", "GapScore", "position_errors_m", "orientation_errors_deg", "summarize_pnp", "PnPSummary",
           "stage_stats_ms", "compute_metrics", "json_safe", "touches_border", "asdict"]

"""Module tracking in the image sequence (paper: "Module Tracking in an Image Sequence").

Each detection is represented by feature points (its centre and four corners; with many
tracks only the centres plus the corners of a spread subset, `max_lk_points`). Pyramidal
Lucas-Kanade optical flow (cv2.calcOpticalFlowPyrLK) from the previous image to the new one
predicts where every track's points moved; a track's predicted centre is the median of its
points' flows applied to its centre, or (normally) the RANSAC homography of all the frame's
good flow vectors applied to it: the modules are periodic, so a single LK vector may lock one
cell or module period off, while the plant is a few nearly coplanar benches. A new detection is associated with a track when
d < alpha * min(w, h) / 2, w and h the median module size of the frame (alpha = 0.8); the
assignment is one-to-one (Hungarian on the distances). Unmatched detections get new ids;
tracks missed for a few frames keep their id and are moved with the median flow of the
frame (a longer history), so a briefly missed module is re-associated with its old id.

Without images (or when LK fails) the prediction falls back to the last per-track velocity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from inspector.types import ModuleDetection


@dataclass(frozen=True, slots=True)
class TrackerParams:
    """alpha : gate factor of the paper [-]; max_missed : frames a track survives unseen [-];
    lk_win_px : LK window [px]; lk_levels : pyramid levels [-]; max_fb_err_px : forward-backward
    consistency limit of a flow vector [px]; max_side_px : images are downscaled for LK so their
    larger side is at most this [px]; max_lk_points : cap on the feature points sent to LK per
    frame (every track's centre, plus the four corners of as many evenly spread tracks as fit;
    0 = no cap) [-]: LK costs ~15 us per point and direction, and the frame homography needs
    far fewer than five points per module."""

    alpha: float = 0.8
    max_missed: int = 5
    lk_win_px: int = 21
    lk_levels: int = 3
    max_fb_err_px: float = 1.5
    max_side_px: int = 640
    max_lk_points: int = 120


@dataclass(frozen=True, slots=True)
class Track:
    """A tracked module in the current frame."""

    track_id: int
    detection_index: int  # index into the frame's detections, -1 if missed this frame
    center_px: tuple[float, float]
    age: int  # frames since the track was created
    missed: int  # consecutive frames without a detection


def match_tracks(pred_px: np.ndarray, det_px: np.ndarray, gate_px: float) -> list[tuple[int, int]]:
    """One-to-one (track, detection) pairs with distance < gate_px (Hungarian on distances)."""
    from scipy.optimize import linear_sum_assignment

    if len(pred_px) == 0 or len(det_px) == 0:
        return []
    d = np.linalg.norm(np.asarray(pred_px)[:, None] - np.asarray(det_px)[None], axis=2)
    big = 1e6
    cost = np.where(d < gate_px, d, big)
    r, c = linear_sum_assignment(cost)
    return [(int(i), int(j)) for i, j in zip(r, c) if cost[i, j] < big]


def median_size_px(dets: Sequence[ModuleDetection]) -> tuple[float, float]:
    """Median (w, h) of the detections' rectangles [px]."""
    if not dets:
        return 0.0, 0.0
    s = np.array([d.size_px for d in dets], float)
    return float(np.median(s[:, 0])), float(np.median(s[:, 1]))


class ModuleTracker:
    """Keeps track ids across frames; the matching itself is the pure `match_tracks`."""

    def __init__(self, params: TrackerParams = TrackerParams()) -> None:
        if not (0 < params.alpha <= 2):
            raise ValueError(f"alpha = {params.alpha} must be in (0, 2]")
        self.p = params
        self._next_id = 0
        self._prev_gray: np.ndarray | None = None
        self._scale = 1.0
        # per track: id -> dict(center (2,), points (5, 2), vel (2,), age, missed)
        self._tracks: dict[int, dict] = {}
        self.last_flow_px = np.zeros(2)

    @property
    def n_tracks(self) -> int:
        return len(self._tracks)

    def _gray(self, image: np.ndarray) -> np.ndarray:
        import cv2

        g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        s = min(1.0, self.p.max_side_px / max(g.shape[:2]))
        self._scale = s
        if s < 1.0:
            g = cv2.resize(g, (int(round(g.shape[1] * s)), int(round(g.shape[0] * s))), interpolation=cv2.INTER_AREA)
        return g

    def _predict(self, gray: np.ndarray | None) -> dict[int, np.ndarray]:
        """Predicted centre of every live track in the new frame."""
        import cv2

        ids = list(self._tracks)
        if not ids:
            return {}
        pred = {i: self._tracks[i]["center"] + self._tracks[i]["vel"] for i in ids}
        if gray is None or self._prev_gray is None or gray.shape != self._prev_gray.shape:
            return pred
        sel = self._lk_points(ids)
        pts = np.concatenate([self._tracks[i]["points"][k] for i, k in zip(ids, sel)]).astype(np.float32) * self._scale
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
        win = (self.p.lk_win_px, self.p.lk_win_px)
        # start from the constant-velocity guess: the periodic cells then cannot pull LK a period off
        guess = (pts + self.last_flow_px.astype(np.float32) * self._scale).reshape(-1, 1, 2).astype(np.float32)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev_gray, gray, pts.reshape(-1, 1, 2), guess, winSize=win,
                                             maxLevel=self.p.lk_levels, criteria=crit,
                                             flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        p0b, stb, _ = cv2.calcOpticalFlowPyrLK(gray, self._prev_gray, p1, None, winSize=win,
                                               maxLevel=self.p.lk_levels, criteria=crit)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - pts, axis=1)
        good = (st.ravel() == 1) & (stb.ravel() == 1) & (fb < self.p.max_fb_err_px * self._scale)
        flow = (p1.reshape(-1, 2) - pts) / self._scale
        if good.any():
            self.last_flow_px = np.median(flow[good], axis=0)
        # The modules are periodic (cells, frames), so single LK vectors can lock one period
        # off. The scene is a few nearly coplanar benches: a RANSAC homography of all good
        # flows predicts every track robustly; per-track flow is the fallback.
        hmg = None
        if good.sum() >= 8:
            src = pts[good] / self._scale
            dst = src + flow[good]
            hmg, _ = cv2.findHomography(src.astype(np.float64), dst.astype(np.float64), cv2.RANSAC, 2.0)
        if hmg is not None:
            cs = np.array([self._tracks[i]["center"] for i in ids], float)
            q = np.hstack([cs, np.ones((len(cs), 1))]) @ hmg.T
            q = q[:, :2] / q[:, 2:3]
            return {i: q[k] for k, i in enumerate(ids)}
        k = 0
        for i, ks in zip(ids, sel):
            n = len(ks)
            g = good[k:k + n]
            if g.sum() >= 2:
                pred[i] = self._tracks[i]["center"] + np.median(flow[k:k + n][g], axis=0)
            elif good.any():
                pred[i] = self._tracks[i]["center"] + self.last_flow_px  # frame-wide motion
            k += n
        return pred

    def _lk_points(self, ids: list[int]) -> list[np.ndarray]:
        """Per track, the indices of its points (0 = centre, 1-4 = corners) that go to LK."""
        n_pts = [len(self._tracks[i]["points"]) for i in ids]
        cap = self.p.max_lk_points
        if cap <= 0 or sum(n_pts) <= cap:
            return [np.arange(n) for n in n_pts]
        n_full = max(0, (cap - len(ids)) // 4)  # tracks that keep their corners too
        full = set(np.round(np.linspace(0, len(ids) - 1, n_full)).astype(int).tolist()) if n_full else set()
        return [np.arange(n) if j in full else np.arange(1) for j, n in enumerate(n_pts)]

    def update(self, image: np.ndarray | None, detections: Sequence[ModuleDetection]) -> list[Track]:
        """Associate this frame's detections with the tracks; returns one Track per live track.

        Every detection appears in exactly one returned Track (new ones get fresh ids).
        """
        gray = None if image is None else self._gray(image)
        pred = self._predict(gray)
        ids = list(pred)
        det_c = np.array([d.center_px for d in detections], float).reshape(-1, 2)
        w, h = median_size_px(detections)
        gate = self.p.alpha * min(w, h) / 2.0
        pairs = match_tracks(np.array([pred[i] for i in ids]).reshape(-1, 2), det_c, gate)
        matched_det = {}
        for ti, di in pairs:
            matched_det[di] = ids[ti]
        out: list[Track] = []
        new_tracks: dict[int, dict] = {}
        # (N, 5, 2) feature points of every detection: centre, then the 4 corners
        all_pts = np.concatenate([det_c.reshape(-1, 1, 2), np.array([d.corners_px for d in detections], float)
                                  .reshape(-1, 4, 2)], axis=1) if len(detections) else np.zeros((0, 5, 2))
        for di in range(len(detections)):
            pts = all_pts[di]
            c = pts[0]
            if di in matched_det:
                tid = matched_det[di]
                old = self._tracks[tid]
                vel = c - old["center"]
                if old["missed"]:  # its centre was a prediction: use the frame's motion
                    vel = self.last_flow_px.copy()
                new_tracks[tid] = {"center": c, "points": pts, "vel": vel, "age": old["age"] + 1, "missed": 0}
            else:
                tid = self._next_id
                self._next_id += 1
                new_tracks[tid] = {"center": c, "points": pts, "vel": self.last_flow_px.copy(), "age": 0, "missed": 0}
            t = new_tracks[tid]
            out.append(Track(tid, di, (float(c[0]), float(c[1])), t["age"], 0))
        if gray is None or self._prev_gray is None:
            vels = [new_tracks[t]["vel"] for t in matched_det.values()]
            if vels:
                self.last_flow_px = np.median(vels, axis=0)
        matched_tracks = set(matched_det.values())
        for tid in ids:
            if tid in matched_tracks:
                continue
            old = self._tracks[tid]
            if old["missed"] + 1 > self.p.max_missed:
                continue
            shift = pred[tid] - old["center"]
            c = pred[tid]
            new_tracks[tid] = {"center": c, "points": old["points"] + shift, "vel": old["vel"],
                               "age": old["age"] + 1, "missed": old["missed"] + 1}
            out.append(Track(tid, -1, (float(c[0]), float(c[1])), old["age"] + 1, old["missed"] + 1))
        self._tracks = new_tracks
        if gray is not None:
            self._prev_gray = gray
        return out

    def reset(self) -> None:
        """Forget every track (ids keep increasing)."""
        self._tracks = {}
        self._prev_gray = None

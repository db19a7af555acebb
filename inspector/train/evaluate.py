"""Detection success of a detector on flight folders with truth (the paper's metric).

    .venv/bin/python -m inspector.train.evaluate data/ppa1 data/ppb --detector unet [--every 1]

Success = detected / possible module instances, possible = every module of
``truth/visible.csv`` (fully inside the frame, not occluded), detected = a detection with
IoU >= 0.5 against the true quad (one detection matches at most one module). Also reports
false positives per frame (detections matching no visible module; detections of partly
visible modules at the border count as false positives here, so this is an upper bound).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import cv2
import numpy as np

from inspector.errors import FlightFolderError
from inspector.vision.postprocess import quad_iou


def read_visible(folder: Path) -> dict[int, list[np.ndarray]]:
    p = folder / "truth" / "visible.csv"
    if not p.is_file():
        raise FlightFolderError(f"{folder}: truth/visible.csv is missing (not a simulated flight?)")
    out: dict[int, list[np.ndarray]] = {}
    with open(p, newline="") as f:
        for r in csv.DictReader(f):
            q = np.array([[float(r[f"u{k}"]), float(r[f"v{k}"])] for k in range(4)])
            out.setdefault(int(r["frame"]), []).append(q)
    return out


def read_frames(folder: Path) -> list[tuple[int, Path]]:
    p = folder / "frames.csv"
    if not p.is_file():
        raise FlightFolderError(f"{folder}: frames.csv is missing")
    with open(p, newline="") as f:
        return [(int(r["frame"]), folder / r["file"]) for r in csv.DictReader(f)]


def match_counts(dets, quads, min_iou: float = 0.5) -> tuple[int, int]:
    """(matched modules, unmatched detections), greedy by IoU."""
    pairs = []
    for i, q in enumerate(quads):
        for j, d in enumerate(dets):
            if abs(d.center_px[0] - q[:, 0].mean()) > 400 or abs(d.center_px[1] - q[:, 1].mean()) > 400:
                continue
            v = quad_iou(d.corners_px, q)
            if v >= min_iou:
                pairs.append((v, i, j))
    pairs.sort(reverse=True)
    used_q, used_d = set(), set()
    for _, i, j in pairs:
        if i not in used_q and j not in used_d:
            used_q.add(i)
            used_d.add(j)
    return len(used_q), len(dets) - len(used_d)


def evaluate_folder(folder: str | Path, detector, every: int = 1) -> dict:
    folder = Path(folder)
    vis = read_visible(folder)
    found = possible = fp = frames = 0
    total_ms = []
    for k, (frame, path) in enumerate(read_frames(folder)):
        if k % every:
            continue
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise FlightFolderError(f"{path}: cannot read the frame")
        dets = detector.detect(img)
        total_ms.append(dets.timings_ms.get("total", float("nan")))
        quads = vis.get(frame, [])
        m, f = match_counts(dets.modules, quads)
        found += m
        possible += len(quads)
        fp += f
        frames += 1
    return {"folder": str(folder), "frames": frames, "possible": possible, "detected": found,
            "success": found / possible if possible else float("nan"),
            "fp_per_frame": fp / frames if frames else float("nan"),
            "total_ms_median": float(np.median(total_ms)) if total_ms else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--detector", default="unet")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--weights", type=Path, default=None)
    a = ap.parse_args()
    from inspector.vision.detector import make_detector

    kw = {"threads": a.threads}
    if a.weights is not None:
        kw["manifest"] = a.weights
    det = make_detector(a.detector, **kw)
    res = [evaluate_folder(f, det, a.every) for f in a.folders]
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

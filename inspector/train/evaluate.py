"""Detection success of a detector on flight folders with truth (the paper's metric).

    .venv/bin/python -m inspector.train.evaluate data/ppa1 data/ppb --detector unet [--every 1]

Success = detected / possible module instances, possible = every module of
``truth/visible.csv`` (fully inside the frame, not occluded), detected = a detection with
IoU >= 0.5 against the true quad (one detection matches at most one module).

False positives per frame are counted properly: a detection is a false positive only if it
matches (IoU >= 0.5) no true module at all. Besides the fully visible modules of
visible.csv, the truth includes every module of the TRUE plant (``truth/plant_truth.geojson``
with the true camera pose: ``truth/poses.csv`` mapped through ``truth/offset.json``) that is
in front of the camera and partly inside the frame, its projected quad clipped to the image
rectangle (border-cut modules); the detection is clipped to the image the same way before
the IoU (a box grown past the border cannot be checked there). Occlusion is not modelled for these extra modules, so a
detection of the visible part of a module hidden behind another row can still count as a
false positive. The old upper bound (detections matching no fully visible module) is
reported as ``unmatched_per_frame``.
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


class ProjectedTruth:
    """Every true module's image quad per frame, clipped to the image (border-cut modules too).

    Parameters
    ----------
    folder : simulated flight folder with camera.json, truth/poses.csv, truth/offset.json and
        truth/plant_truth.geojson (falls back to plant.geojson, which differs from the rendered
        plant by the per-bench jitter, when plant_truth.geojson is absent)
    """

    def __init__(self, folder: str | Path) -> None:
        from inspector.camera import CameraModel
        from inspector.plant import load_plant

        folder = Path(folder)
        self.cam = CameraModel.load(folder / "camera.json")
        truth = folder / "truth" / "plant_truth.geojson"
        self.plant = load_plant(truth if truth.is_file() else folder / "plant.geojson")
        r = np.eye(3)
        t = np.zeros(3)
        off = folder / "truth" / "offset.json"
        if truth.is_file() and off.is_file():
            d = json.loads(off.read_text())
            r, t = np.asarray(d["r_model_from_true"], float), np.asarray(d["t_model_from_true_m"], float)
        poses = folder / "truth" / "poses.csv"
        if not poses.is_file():
            raise FlightFolderError(f"{folder}: truth/poses.csv is missing (not a simulated flight?)")
        self._poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        from inspector.types import matrix_from_quat_wxyz

        with open(poses, newline="") as f:
            for row in csv.DictReader(f):
                r_m = matrix_from_quat_wxyz([float(row[k]) for k in ("qw", "qx", "qy", "qz")])
                c_m = np.array([float(row["x_m"]), float(row["y_m"]), float(row["z_m"])])
                # pose in the model frame -> the true plant's frame: p_true = R^T (p_model - t)
                self._poses[int(row["frame"])] = (r.T @ r_m, r.T @ (c_m - t))
        w, h = self.cam.width, self.cam.height
        self._image = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float32)

    def quads(self, frame: int) -> list[np.ndarray]:
        """(K, 2) convex polygons [px] of the modules partly or fully inside `frame`."""
        from inspector.camera import project_points
        from inspector.types import Pose

        if frame not in self._poses:
            raise FlightFolderError(f"truth/poses.csv has no frame {frame}")
        pose = Pose(*self._poses[frame])
        px, z = project_points(self.cam, pose, self.plant.corners_m.reshape(-1, 3))
        px, z = px.reshape(-1, 4, 2), z.reshape(-1, 4)
        w, h = self.cam.width, self.cam.height
        ok = (z > 0.5).all(1) & (px[..., 0].max(1) > 0) & (px[..., 0].min(1) < w - 1) \
            & (px[..., 1].max(1) > 0) & (px[..., 1].min(1) < h - 1)
        out = []
        for q in px[ok]:
            area, poly = cv2.intersectConvexConvex(q.astype(np.float32), self._image)
            if area > 1.0 and poly is not None:
                out.append(poly.reshape(-1, 2))
        return out


def count_false_positives(dets, used: set[int], all_quads: list[np.ndarray], min_iou: float = 0.5,
                          image_wh: tuple[int, int] | None = None, at_border: list | None = None) -> int:
    """Detections not in `used` (matched to a visible module) matching no true module either.

    With `image_wh` each detection is clipped to the image rectangle first (as the truth is);
    `at_border`, a list, then receives one bool per false positive: does the detection reach
    within 2 px of the image border (a cut module's sliver rather than a spurious interior box)?
    """
    fp = 0
    rect = None
    if image_wh is not None:
        w, h = image_wh
        rect = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float32)
    for j, d in enumerate(dets):
        if j in used:
            continue
        cx, cy = d.center_px
        poly = np.asarray(d.corners_px, np.float32)
        if rect is not None:
            area, clipped = cv2.intersectConvexConvex(cv2.convexHull(poly), rect)
            if area <= 1.0 or clipped is None:
                fp += 1
                continue
            poly = clipped.reshape(-1, 2)
        hit = False
        border = bool(rect is not None and (poly.min() < 1.5 or poly[:, 0].max() > image_wh[0] - 2.5
                                            or poly[:, 1].max() > image_wh[1] - 2.5))
        for q in all_quads:
            if abs(cx - q[:, 0].mean()) > 400 or abs(cy - q[:, 1].mean()) > 400:
                continue
            if quad_iou(poly, q) >= min_iou:
                hit = True
                break
        fp += not hit
        if not hit and at_border is not None:
            at_border.append(border)
    return fp


def match_counts(dets, quads, min_iou: float = 0.5) -> tuple[int, int]:
    """(matched modules, unmatched detections), greedy by IoU."""
    k, used = match_visible(dets, quads, min_iou)
    return k, len(dets) - len(used)


def match_visible(dets, quads, min_iou: float = 0.5) -> tuple[int, set[int]]:
    """(matched modules, indices of the matched detections), greedy by IoU."""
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
    return len(used_q), used_d


def evaluate_folder(folder: str | Path, detector, every: int = 1, max_frames: int | None = None) -> dict:
    """Detection success, false positives per frame and timings of `detector` on `folder`.

    Parameters
    ----------
    folder : simulated flight folder (truth/ needed)
    detector : anything with ``detect(image_bgr) -> Detections``
    every : use every `every`-th frame
    max_frames : only the first `max_frames` frames of frames.csv (before `every`)
    """
    import time

    folder = Path(folder)
    vis = read_visible(folder)
    truth = ProjectedTruth(folder)
    found = possible = fp = unmatched = frames = 0
    fp_border: list[bool] = []
    total_ms, cpu_ms = [], []
    for k, (frame, path) in enumerate(read_frames(folder)):
        if max_frames is not None and k >= max_frames:
            break
        if k % every:
            continue
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise FlightFolderError(f"{path}: cannot read the frame")
        c0 = time.process_time()
        dets = detector.detect(img)
        cpu_ms.append((time.process_time() - c0) * 1e3)
        total_ms.append(dets.timings_ms.get("total", float("nan")))
        quads = vis.get(frame, [])
        m, used = match_visible(dets.modules, quads)
        found += m
        possible += len(quads)
        unmatched += len(dets.modules) - len(used)
        fp += count_false_positives(dets.modules, used, truth.quads(frame),
                                    image_wh=(img.shape[1], img.shape[0]), at_border=fp_border)
        frames += 1
    nan = float("nan")
    return {"folder": str(folder), "frames": frames, "possible": possible, "detected": found,
            "success": found / possible if possible else nan,
            "fp_per_frame": fp / frames if frames else nan,
            "fp_interior_per_frame": (fp - sum(fp_border)) / frames if frames else nan,
            "fp_border_per_frame": sum(fp_border) / frames if frames else nan,
            "unmatched_per_frame": unmatched / frames if frames else nan,
            "total_ms_median": float(np.median(total_ms)) if total_ms else nan,
            "cpu_ms_median": float(np.median(cpu_ms)) if cpu_ms else nan}


def unet_width_of_folder(folder: str | Path, width: str) -> int:
    """`width` as an int, or for "auto" the width `inspector replay --unet-width auto` picks for
    the flight folder (its plant, inspected row, camera and whole GNSS track)."""
    if width != "auto":
        return int(width)
    from inspector.plant import load_plant
    from inspector.record import read_flight
    from inspector.replay import row_view_short_px
    from inspector.vision.unet import auto_unet_width

    flight = read_flight(Path(folder), truth=False)
    plant = load_plant(flight.plant_path)
    t, ft = flight.telemetry.t_s, flight.frames.t_s
    in_span = (t >= ft.min() - 1.0) & (t <= ft.max() + 1.0)  # as the replay of every frame
    short = row_view_short_px(flight, plant, flight.inspected_row, flight.camera, in_span)
    if short is None:
        raise FlightFolderError(f"{folder}: --unet-width auto needs GNSS positions in telemetry.csv")
    return auto_unet_width(short, (flight.camera.width, flight.camera.height))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--detector", default="unet")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--weights", type=Path, default=None, help="manifest.toml to load the model from")
    ap.add_argument("--unet-width", default="480", metavar="W|auto",
                    help="U-Net input width [px] (multiple of 16) or auto (per folder, from its GNSS track "
                         "and plant, as `inspector replay --unet-width auto`)")
    ap.add_argument("--model", default="unet",
                    help="U-Net manifest entry (unet_thermal: the thermal net, at its manifest content aspect)")
    a = ap.parse_args()
    from inspector.vision.detector import make_detector

    kw = {"threads": a.threads}
    if a.weights is not None:
        kw["manifest"] = a.weights
    res = []
    for f in a.folders:
        extra = {}
        if a.detector == "unet":
            from inspector.vision.unet import unet_sizes

            if a.model == "unet":
                extra = unet_sizes(unet_width_of_folder(f, a.unet_width))
            else:
                from inspector.weights import load_manifest

                e = load_manifest(a.weights).entry(a.model)
                width = e.content_width if a.unet_width == "auto" else int(a.unet_width)
                extra = {**unet_sizes(width, aspect=(e.content_width, e.content_height)), "model": a.model}
        det = make_detector(a.detector, **kw, **extra)
        r = evaluate_folder(f, det, a.every, a.max_frames)
        if extra:
            r["unet_input"] = list(extra["input_size"])
            r["model"] = a.model
        res.append(r)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

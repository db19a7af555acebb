"""Benchmark: edge-based detector (inspector.vision.edge) latency and detection quality.

    .venv/bin/python -m bench.bench_edge [--repeat 60] [--frames 40] [--only latency|quality]

- ``edge_latency_1080p``: per-stage and total time [ms] (median, p95) at 1920x1080 input on a
  rendered ppa1 frame, without and with pre-segmentation (the trained 400x225 pre-segmentation
  U-Net when weights/manifest.toml has it, else an *oracle* mask callable: the renderer's
  row-area truth resized to 400x225, reported as such). Target (issue 4): <= 30 ms median
  without pre-segmentation. The machine is shared: load average and CPU count are reported,
  and next to the wall-clock stages the process CPU time per call (all threads) is given,
  which is less sensitive to other processes on a loaded machine.
- ``edge_quality``: detection success (IoU >= 0.5 with a module of truth/visible.csv),
  false positives per frame and corner error [px] of the matched modules on rendered ppa1,
  ppa2, ppb and held-out replicas (``sitl.dataset.make_flight``, first ``--frames`` frames with
  a stride), without and with the oracle pre-segmentation mask.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_MEDIAN_MS = 30.0
_CACHE = Path(tempfile.gettempdir()) / "inspector_bench_edge"


def _flight(name: str, frames: int):
    """A rendered replica flight folder (cached under the temp dir) read with its truth."""
    from inspector.record import read_flight
    from sitl.dataset import make_flight

    folder = _CACHE / f"{name}-{frames}"
    if not (folder / "frames.csv").exists():
        make_flight(name, folder, frames=frames, overwrite=True, progress=False)
    return read_flight(folder)


def _module_size_m(flight) -> tuple[float, float]:
    from inspector.plant import load_plant

    plant = load_plant(flight.plant_path)
    row = flight.inspected_row if flight.inspected_row is not None else plant.row_ids()[0]
    m = plant.modules[int(plant.row_modules(row)[0])]
    return float(m.width_m), float(m.height_m)


def quad_iou(a: np.ndarray, b: np.ndarray) -> float:
    import cv2

    a32, b32 = np.asarray(a, np.float32), np.asarray(b, np.float32)
    inter, _ = cv2.intersectConvexConvex(a32, b32)
    union = cv2.contourArea(a32) + cv2.contourArea(b32) - inter
    return float(inter / union) if union > 0 else 0.0


def score_frame(detections, truth_px: np.ndarray) -> dict:
    """Match detections to true quads (greedy by IoU >= 0.5, one-to-one).

    Returns possible, matched, false_pos and the corner errors (K*4,) [px] of the matches.
    """
    quads = [d.corners_px for d in detections.modules]
    pairs = []
    for i, t in enumerate(truth_px):
        c = t.mean(axis=0)
        for j, q in enumerate(quads):
            if np.linalg.norm(q.mean(axis=0) - c) > np.linalg.norm(t[0] - t[2]):
                continue
            iou = quad_iou(q, t)
            if iou >= 0.5:
                pairs.append((iou, i, j))
    used_t, used_d, errs = set(), set(), []
    for iou, i, j in sorted(pairs, reverse=True):
        if i in used_t or j in used_d:
            continue
        used_t.add(i)
        used_d.add(j)
        errs.extend(np.linalg.norm(quads[j] - truth_px[i], axis=1).tolist())
    return {"possible": len(truth_px), "matched": len(used_t), "false_pos": len(quads) - len(used_d), "errs": errs}


def evaluate_flight(name: str, frames: int = 40, stride: int = 1, preseg: bool | str = False,
                    detector_kwargs: dict | None = None) -> dict:
    """Detection success / false positives / corner errors of the edge detector on a replica.

    preseg : False (none), True or "oracle" (renderer row-area truth at 400x225), "unet" (the
        trained pre-segmentation U-Net of weights/manifest.toml, ``PreSegmenter.mask_lowres``)
    """
    import cv2

    from inspector.vision.edge import EdgeDetector

    fl = _flight(name, frames)
    kw = {"module_size_m": _module_size_m(fl)}
    kw.update(detector_kwargs or {})
    current: dict = {}
    mask_fn = None
    if preseg == "unet":
        from inspector.vision.unet import PreSegmenter

        mask_fn = PreSegmenter(threads=2).mask_lowres
    elif preseg:
        masks = _row_masks(fl)

        def mask_fn(img):  # noqa: ANN001 - the oracle for the frame being evaluated
            return masks[current["frame"]]
    det = EdgeDetector(fl.camera, mask_fn=mask_fn, **kw)
    tot = {"possible": 0, "matched": 0, "false_pos": 0, "frames": 0, "row_possible": 0, "row_matched": 0}
    errs: list[float] = []
    times = []
    for i in range(0, len(fl.frames.frame), stride):
        frame = int(fl.frames.frame[i])
        ids, truth_px = fl.truth.visible_in(frame)
        truth_px = np.asarray(truth_px).reshape(-1, 4, 2)
        img = fl.load_frame(i)
        current["frame"] = frame
        res = det.detect(img)
        times.append(res.timings_ms["total"])
        s = score_frame(res, truth_px)
        for k in ("possible", "matched", "false_pos"):
            tot[k] += s[k]
        on_row = np.array([int(m.split("-")[0]) == fl.inspected_row for m in ids], bool)
        if on_row.any():
            s_row = score_frame(res, truth_px[on_row])
            tot["row_possible"] += s_row["possible"]
            tot["row_matched"] += s_row["matched"]
        tot["frames"] += 1
        errs.extend(s["errs"])
    e = np.asarray(errs)
    return {
        "flight": name, "frames": tot["frames"],
        "preseg": {"unet": "pre-segmentation U-Net"}.get(preseg, "oracle row mask") if preseg else None,
        "possible": tot["possible"], "success": round(tot["matched"] / max(tot["possible"], 1), 4),
        "inspected_row_possible": tot["row_possible"],
        "inspected_row_success": round(tot["row_matched"] / max(tot["row_possible"], 1), 4),
        "false_pos_per_frame": round(tot["false_pos"] / max(tot["frames"], 1), 3),
        "corner_err_median_px": round(float(np.median(e)), 3) if e.size else None,
        "corner_err_p90_px": round(float(np.percentile(e, 90)), 3) if e.size else None,
        "corner_within_1p5px": round(float((e <= 1.5).mean()), 4) if e.size else None,
        "total_ms_median": round(float(np.median(times)), 2),
    }


def _row_masks(fl) -> dict:
    """Oracle row-area masks (400x225) of every frame of a flight folder, from the renderer."""
    import cv2

    from inspector.plant import load_plant
    from sitl.dataset import DATASETS, truth_plant
    from sitl.render import Renderer
    from sitl.world import Appearance, World

    d = DATASETS[fl.name] if fl.name in DATASETS else None
    truth_path = fl.path / "truth" / "plant_truth.geojson"
    plant = load_plant(truth_path) if truth_path.exists() else truth_plant(d)[0]
    ren = Renderer(World(plant, Appearance()), fl.camera, seed=0)
    offset_path = fl.path / "truth" / "offset.json"
    out = {}
    for i, frame in enumerate(fl.frames.frame):
        pose_model = fl.truth.pose(int(frame))
        pose = _model_to_true(pose_model, offset_path)
        t = ren.render_truth(pose, masks=True)
        out[int(frame)] = cv2.resize(t.row_mask, (400, 225), interpolation=cv2.INTER_AREA)
        out[int(frame)] = np.where(out[int(frame)] > 127, np.uint8(255), np.uint8(0))
    return out


def _model_to_true(pose_model, offset_path: Path):
    """truth/poses.csv is T_model_from_cam; the renderer needs the true-world pose."""
    from inspector.types import Pose

    if not offset_path.exists():
        return pose_model
    from sitl.world import ModelOffset

    off = ModelOffset.from_json_dict(json.loads(offset_path.read_text()))
    r, t = off.r_model_from_true, np.asarray(off.t_model_from_true_m, float)
    return Pose(r.T @ pose_model.r_world_from_cam, r.T @ (pose_model.position_m - t))


# --------------------------------------------------------------------------- benchmarks
def _stats(v) -> dict:
    a = np.asarray(v)
    return {"median_ms": round(float(np.median(a)), 3), "p95_ms": round(float(np.percentile(a, 95)), 3)}


def edge_latency_1080p(repeat: int = 60) -> dict:
    from inspector.errors import WeightsError
    from inspector.vision.edge import EdgeDetector

    fl = _flight("ppa1", 12)
    img = fl.load_frame(len(fl.frames.frame) - 1)
    frame = int(fl.frames.frame[-1])
    out = {"input": f"{img.shape[1]}x{img.shape[0]}", "repeat": repeat, "cpus": os.cpu_count(),
           "loadavg_1min_before": round(os.getloadavg()[0], 2)}
    variants = {"no_preseg": None}
    try:
        from inspector.vision.unet import PreSegmenter

        pre = PreSegmenter(threads=2)
        variants["preseg_unet"] = pre.mask_lowres
    except (WeightsError, ImportError, FileNotFoundError) as e:
        out["preseg_unet"] = {"available": False, "reason": str(e)}
        masks = _row_masks(fl)
        variants["preseg_oracle_mask"] = lambda im: masks[frame]
    for name, fn in variants.items():
        det = EdgeDetector(fl.camera, mask_fn=fn, module_size_m=_module_size_m(fl))
        for _ in range(5):
            det.detect(img)
        stages: dict[str, list[float]] = {}
        cpu = []
        for _ in range(repeat):
            c0 = time.process_time()
            t = det.detect(img).timings_ms
            cpu.append((time.process_time() - c0) * 1e3)
            for k, v in t.items():
                stages.setdefault(k, []).append(v)
        out[name] = {"stages": {k: _stats(v) for k, v in stages.items()}, "process_cpu": _stats(cpu),
                     "detections": len(det.detect(img).modules)}
    out["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
    out["target_median_ms"] = TARGET_MEDIAN_MS
    out["meets_target"] = out["no_preseg"]["stages"]["total"]["median_ms"] <= TARGET_MEDIAN_MS
    return out


def edge_quality(frames: int = 40, stride: int = 2) -> dict:
    from inspector.errors import WeightsError

    out = {}
    for name in ("ppa1", "ppa2", "ppb", "heldout"):
        out[name] = evaluate_flight(name, frames, stride)
        out[name + "_preseg"] = evaluate_flight(name, frames, stride, preseg=True)
        try:
            out[name + "_preseg_unet"] = evaluate_flight(name, frames, stride, preseg="unet")
        except (WeightsError, ImportError, FileNotFoundError) as e:
            out[name + "_preseg_unet"] = {"available": False, "reason": str(e)}
    out["target_success"] = 0.98
    return out


BENCHMARKS = {"edge_latency_1080p": edge_latency_1080p, "edge_quality": edge_quality}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=60)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--only", choices=("latency", "quality"))
    a = ap.parse_args()
    res = {}
    if a.only in (None, "latency"):
        res["edge_latency_1080p"] = edge_latency_1080p(a.repeat)
    if a.only in (None, "quality"):
        res["edge_quality"] = edge_quality(a.frames)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

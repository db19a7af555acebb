"""Benchmark: structure + anchors + tracking + association time per frame.

    .venv/bin/python -m bench.bench_tracking

A synthetic flight along the middle row of a 3-row plant (neighbouring rows in view), truth
quads with noise/drops/false positives as detections, simple rendered frames for the gap
histograms and LK flow. Reports median and p95 per stage [ms, wall] at 1920x1080 and 960x540,
the CPU time of the whole `Associator.update` per frame (``time.process_time``; the machine is
shared, so wall time alone overstates the cost), the load average, and the fraction of
correctly associated modules (paper: tracking 3 ms on a 4-core i7). The first frame (imports)
is not timed.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np


def _run(width: int, height: int, n_frames: int = 30) -> dict:
    from inspector.vision.association import Associator, AssociationParams
    from tests import scenes

    plant = scenes.make_plant()
    cam = scenes.small_camera(width, height)
    poses = scenes.flight_poses(plant, 1, -4.0, 0.33, n_frames, standoff_m=16, wobble_deg=0.5)
    frames = []
    rng = np.random.default_rng(0)
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose)
        frames.append((tf, scenes.render(plant, cam, pose, seed=k),
                       scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=0.04, n_false=2, cam=cam)))
    assoc = Associator(plant, cam, 1, AssociationParams())
    stages: dict[str, list[float]] = {}
    ok = bad = 0
    cpu = []
    load0 = os.getloadavg()[0]
    for k, (tf, img, dets) in enumerate(frames):
        c0 = time.process_time()
        a = assoc.update(k, k / 3.0, dets, img)
        if k > 0:
            cpu.append((time.process_time() - c0) * 1e3)
        for name, v in a.timings_ms.items():
            stages.setdefault(name, []).append(v)
        stages.setdefault("total", []).append(sum(a.timings_ms.values()))
        centres = tf.visible_px.mean(axis=1)
        for ad in a.detections:
            if ad.module_id is None:
                continue
            j = int(np.argmin(np.linalg.norm(centres - np.asarray(ad.detection.center_px), axis=1)))
            ok += plant.ids[tf.visible_idx[j]] == ad.module_id
            bad += plant.ids[tf.visible_idx[j]] != ad.module_id
    out = {f"{n}_median_ms": float(np.median(v)) for n, v in stages.items()}
    out.update({f"{n}_p95_ms": float(np.percentile(v, 95)) for n, v in stages.items()})
    out["total_cpu_median_ms"] = float(np.median(cpu))
    out["total_cpu_p95_ms"] = float(np.percentile(cpu, 95))
    out["load_avg_1min"] = [round(load0, 2), round(os.getloadavg()[0], 2)]
    out["associated_correct"] = ok / max(1, ok + bad)
    out["associated_per_frame"] = (ok + bad) / len(frames)
    return out


BENCHMARKS = {
    "tracking_association_1080p": lambda: _run(1920, 1080),
    "tracking_association_540p": lambda: _run(960, 540),
}

if __name__ == "__main__":
    print(json.dumps({k: f() for k, f in BENCHMARKS.items()}, indent=2))

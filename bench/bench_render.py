"""Renderer throughput at 1920x1080 on one core (OpenCV limited to 1 thread), on a PPA1-like
oblique inspection view (the paper's geometry: 12 m standoff, neighbouring rows in view).

    python -m bench.bench_render          # prints the JSON
"""

from __future__ import annotations

import json
import os
import time

import numpy as np


def _scene():
    from inspector.camera import h20t_wide_1080p
    from sitl.dataset import DATASETS, truth_plant
    from sitl.render import Renderer
    from sitl.trajectory import InspectionPass, ScriptedInspection
    from sitl.world import Appearance, Lighting, World

    d = DATASETS["ppa1"]
    plant, row = truth_plant(d)
    traj = ScriptedInspection(plant, InspectionPass(row, d.distance_m, d.max_speed_m_s, d.n_frames / d.fps), 1)
    world = World.random(plant, 1, Appearance(), Lighting.from_sun_angles(d.sun_az_deg, d.sun_el_deg))
    cam = h20t_wide_1080p()
    return Renderer(world, cam, seed=1), traj


def render_1080p(frames: int = 40) -> dict:
    """Median / p95 time per rendered 1920x1080 frame, with and without truth, one thread."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        ren, traj = _scene()
        times = np.linspace(20.0, traj.duration_s - 20.0, frames)
        poses = [traj.state(float(t)).pose for t in times]
        for pose in poses:  # warm the texture cache (mip levels are built on first use)
            ren.render(pose)
        plain, cpu, with_truth = [], [], []
        for t, pose in zip(times, poses):
            t0, c0 = time.perf_counter(), time.process_time()
            ren.render(pose, t_s=float(t), motion_blur_px=(0.0, 0.0))
            plain.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            t0 = time.perf_counter()
            ren.render_with_truth(pose, t_s=float(t))
            with_truth.append(time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(threads)
    med = float(np.median(plain))
    return {"frame_ms_median": round(1e3 * med, 2), "frame_ms_p95": round(1e3 * float(np.percentile(plain, 95)), 2),
            "fps_median": round(1.0 / med, 1), "cpu_ms_median": round(1e3 * float(np.median(cpu)), 2),
            "fps_cpu_median": round(1.0 / float(np.median(cpu)), 1),
            "with_truth_ms_median": round(1e3 * float(np.median(with_truth)), 2),
            "frames": frames, "threads": 1, "size": "1920x1080", "target_fps": 25,
            "load_avg_1min": round(os.getloadavg()[0], 2)}


BENCHMARKS = {"render_1080p": render_1080p}

if __name__ == "__main__":
    print(json.dumps(render_1080p(), indent=2))

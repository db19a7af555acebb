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
        stages = _stages(ren, times, poses)
    finally:
        cv2.setNumThreads(threads)
    med = float(np.median(plain))
    return {"frame_ms_median": round(1e3 * med, 2), "frame_ms_p95": round(1e3 * float(np.percentile(plain, 95)), 2),
            "fps_median": round(1.0 / med, 1), "cpu_ms_median": round(1e3 * float(np.median(cpu)), 2),
            "fps_cpu_median": round(1.0 / float(np.median(cpu)), 1),
            "with_truth_ms_median": round(1e3 * float(np.median(with_truth)), 2),
            "stage_ms_median": stages, "frames": frames, "threads": 1, "size": "1920x1080", "target_fps": 25,
            "load_avg_1min": round(os.getloadavg()[0], 2)}


def _stages(ren, times, poses) -> dict:
    """Median time per stage of `Renderer.render` (same calls, timed one by one) [ms]."""
    import cv2

    from sitl.render import remap_banded

    acc: dict[str, list[float]] = {"ground": [], "benches": [], "glare": [], "distortion": [], "exposure_noise": []}
    for t, pose in zip(times, poses):
        canvas = ren._canvas
        t0 = time.process_time()
        order, quads = ren._visible_chunks(pose)
        ren._draw_ground(pose, canvas, order, quads)
        t1 = time.process_time()
        ren._draw_benches(pose, canvas, order, quads)
        t2 = time.process_time()
        ren._draw_glare(pose, canvas, None, ren.world.lighting.glare_strength, order, quads,
                        cover=ren._cover if order else None)
        t3 = time.process_time()
        img = remap_banded(canvas, ren._map1, ren._map2, cv2.INTER_LINEAR, cv2.BORDER_REPLICATE)
        t4 = time.process_time()
        cv2.multiply(img, ren._vignette, dst=img, scale=1.0 / 255.0)
        h, w = img.shape[:2]
        cv2.add(img, ren._noise_pos[:h, :w], dst=img)
        cv2.subtract(img, ren._noise_neg[:h, :w], dst=img)
        t5 = time.process_time()
        for k, a, b in (("ground", t0, t1), ("benches", t1, t2), ("glare", t2, t3), ("distortion", t3, t4),
                        ("exposure_noise", t4, t5)):
            acc[k].append(b - a)
    return {k: round(1e3 * float(np.median(v)), 2) for k, v in acc.items()}


BENCHMARKS = {"render_1080p": render_1080p}

if __name__ == "__main__":
    print(json.dumps(render_1080p(), indent=2))

"""Plant model and geodesy benchmarks (issue 2: loading plant_a_full < 0.2 s)."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


def _times_s(fn, repeat: int, cpu: list[float] | None = None) -> list[float]:
    """Wall times [s] of `repeat` calls; the process CPU times go to `cpu` when given (on a shared
    machine the CPU time shows the cost without the waiting for a core)."""
    out = []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.process_time() - c0)
    return out


def plant_a_full_load(repeat: int = 9) -> dict:
    """load_plant of the 4974-module plant (JSON parse + validation + ENU), after one warm-up."""
    from inspector.plant import load_plant

    path = MISSIONS / "plant_a_full.geojson"
    plant = load_plant(path)
    cpu: list[float] = []
    t = _times_s(lambda: load_plant(path), repeat, cpu)
    med = statistics.median(t)
    return {"modules": len(plant), "file_mb": round(path.stat().st_size / 1e6, 3), "repeat": repeat,
            "median_s": round(med, 4), "min_s": round(min(t), 4), "max_s": round(max(t), 4),
            "cpu_median_s": round(statistics.median(cpu), 4), "target_s": 0.2, "meets_target": med < 0.2}


def geodesy_throughput(n: int = 200_000, repeat: int = 5) -> dict:
    """LocalFrame.to_enu / to_geodetic on n random points within 2 km of the origin."""
    from inspector.geo import LocalFrame

    f = LocalFrame(14.417, 50.096, 300.0)
    rng = np.random.default_rng(0)
    enu = np.column_stack([rng.uniform(-2000, 2000, (n, 2)), rng.uniform(-50, 200, n)])
    lon, lat, h = f.to_geodetic(enu)
    t_fwd = statistics.median(_times_s(lambda: f.to_enu(lon, lat, h), repeat))
    t_inv = statistics.median(_times_s(lambda: f.to_geodetic(enu), repeat))
    err = float(np.abs(f.to_enu(lon, lat, h) - enu).max())
    return {"points": n, "to_enu_points_per_s": round(n / t_fwd), "to_geodetic_points_per_s": round(n / t_inv),
            "round_trip_max_err_m": err}


def plant_a_full_frustum(repeat: int = 21) -> dict:
    """modules_in_frustum over all 4974 modules for a 1080p camera 12 m from a row."""
    from inspector.camera import h20t_wide_1080p, look_at
    from inspector.plant import load_plant

    plant = load_plant(MISSIONS / "plant_a_full.geojson")
    cam = h20t_wide_1080p()
    row = plant.row_modules(3)
    target = plant.centers_m[row].mean(axis=0)
    n = plant.row_normal(3)
    pose = look_at(target + 12.0 * n, target)
    visible = plant.modules_in_frustum(cam, pose)
    t = _times_s(lambda: plant.modules_in_frustum(cam, pose), repeat)
    return {"modules": len(plant), "visible": int(visible.size), "median_ms": round(1000 * statistics.median(t), 3)}


BENCHMARKS = {
    "plant_a_full_load": plant_a_full_load,
    "geodesy_throughput": geodesy_throughput,
    "plant_a_full_frustum": plant_a_full_frustum,
}

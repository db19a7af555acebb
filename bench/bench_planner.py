"""Planner benchmark (issue 8: planning the plant_a_full plant, ~4974 modules, takes < 1 s)."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


def plan_plant_a_full(repeat: int = 5) -> dict:
    """Planner construction (row geometry) + plan() of every row of plant_a_full at the mission time,
    including the day scan for the inspection windows; the plant is loaded once beforehand."""
    from inspector.config import load_mission
    from inspector.mission.planner import planner_from_mission
    from inspector.plant import load_plant

    cfg = load_mission(MISSIONS / "plant_a_full.toml")
    plant = load_plant(cfg.mission.plant)
    times = []
    plan = None
    for _ in range(repeat + 1):  # first run is a warm-up (imports, pysolar tables)
        t0 = time.perf_counter()
        planner = planner_from_mission(cfg, plant=plant)
        plan = planner.plan(cfg.mission.time)
        times.append(time.perf_counter() - t0)
    t = times[1:]
    med = statistics.median(t)
    return {"modules": len(plant), "rows": len(plan.rows), "refused": len(plan.refusals), "repeat": repeat,
            "median_s": round(med, 4), "min_s": round(min(t), 4), "max_s": round(max(t), 4),
            "total_distance_m": round(plan.total_distance_m, 1), "total_duration_s": round(plan.total_duration_s, 1),
            "target_s": 1.0, "meets_target": med < 1.0}


BENCHMARKS = {"plan_plant_a_full": plan_plant_a_full}

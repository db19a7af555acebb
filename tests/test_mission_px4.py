"""The mission controller against real PX4 SITL (SIH) with the simulated camera rendering from
the pose PX4 reports on its second MAVLink link (GCS port). Skipped, with the reason, where the
PX4 binary is absent (../shared/px4-sitl or INSPECTOR_PX4_SITL)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sitl.px4 import Px4Home, Px4Sitl, px4_available
from tests.mission_helpers import REPO, short_mission

OK, WHY = px4_available()
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900),
              pytest.mark.skipif(not OK, reason=WHY or "PX4 SITL not available")]


def test_fly_short_mission_on_px4_sitl_with_sim_camera(tmp_path):
    import numpy as np

    from inspector.config import load_mission
    from inspector.mission.planner import planner_from_mission
    from inspector.plant import load_plant

    mission = short_mission(tmp_path / "m", cols=10)
    cfg = load_mission(mission)
    plant = load_plant(cfg.mission.plant)
    plan = planner_from_mission(cfg, plant).plan(cfg.mission.time)
    lon, lat, h = plant.frame.to_geodetic(np.asarray(plan.home_m, float))
    instance = 3
    with Px4Sitl(tmp_path / "px4", instance=instance, home=Px4Home(float(lat), float(lon), float(h))) as px4:
        out = tmp_path / "run"
        cmd = [sys.executable, "-m", "inspector.cli", "fly", str(mission), "--connect", px4.mavsdk_url,
               "--camera", "sim", "--pose-link", "udpin:0.0.0.0:14550", "--headless", "--out", str(out)]
        p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=800)
    s = json.loads((out / "summary.json").read_text())
    assert s["landed"] is True, (s["outcome"], p.stdout[-2000:], p.stderr[-2000:])
    assert s["coverage"] >= 0.99, s
    assert p.returncode == 0

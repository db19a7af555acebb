"""The mission controller against real PX4 SITL (SIH) with the simulated camera rendering from
the pose PX4 reports on its GCS MAVLink link. Skipped, with the reason, where the PX4 binary is
absent (../shared/px4-sitl or INSPECTOR_PX4_SITL).

PX4 instance N (a free one is picked) streams its offboard/API link to 14540+N (MAVSDK here)
and opens its GCS link on local port 18570+N (px4-rc.mavlink); the camera's pose link sends
its heartbeat to that port (``udpout:127.0.0.1:18570+N``), so PX4 answers to it alone and
other PX4 instances on the machine cannot feed it their poses."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sitl.px4 import Px4Home, Px4Sitl, px4_available
from tests.conftest import _pick_px4_instance
from tests.mission_helpers import REPO, coverage_failure, missing_files, short_mission

OK, WHY = px4_available()
pytestmark = [pytest.mark.slow, pytest.mark.px4, pytest.mark.timeout(900),
              pytest.mark.skipif(not OK, reason=WHY or "PX4 SITL not available")]


def _fly_on_px4(tmp_path, mission):
    """`inspector fly MISSION --camera sim` against a fresh PX4 SITL instance with its home at the
    plan's home; returns (summary, completed process, run folder)."""
    import numpy as np

    from inspector.config import load_mission
    from inspector.mission.planner import planner_from_mission
    from inspector.plant import load_plant

    cfg = load_mission(mission)
    plant = load_plant(cfg.mission.plant)
    plan = planner_from_mission(cfg, plant).plan(cfg.mission.time)
    lon, lat, h = plant.frame.to_geodetic(np.asarray(plan.home_m, float))
    instance = _pick_px4_instance()
    out = tmp_path / "run"
    with Px4Sitl(tmp_path / "px4", instance=instance, home=Px4Home(float(lat), float(lon), float(h))) as px4:
        cmd = [sys.executable, "-m", "inspector.cli", "fly", str(mission), "--connect", px4.mavsdk_url,
               "--camera", "sim", "--pose-link", f"udpout:127.0.0.1:{18570 + instance}",
               "--pose-sysid", str(px4.sysid), "--headless", "--out", str(out)]
        p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=800)
    assert (out / "summary.json").exists(), p.stdout[-2000:] + p.stderr[-2000:]
    return json.loads((out / "summary.json").read_text()), p, out


def test_fly_short_mission_on_px4_sitl_with_sim_camera(tmp_path):
    s, p, out = _fly_on_px4(tmp_path, short_mission(tmp_path / "m", cols=10))
    assert s["landed"] is True, (s["outcome"], p.stdout[-2000:], p.stderr[-2000:])
    assert s["outcome"] == "completed", (s["outcome"], s["events_tail"])
    assert s["coverage"] >= 0.99, coverage_failure(out, s)
    assert s["modules_with_verified_patch"] >= 0.99 * s["modules_total"], coverage_failure(out, s)
    assert s["setpoint_rate_hz"] >= 19.0 and s["setpoint_gap_p99_s"] <= 0.1, s
    assert not missing_files(out), missing_files(out)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]


def test_fly_thermal_only_mission_on_px4_sitl(tmp_path):
    # mission.camera = "thermal": `inspector fly --camera sim` renders the thermal camera alone
    # (sitl.compose.make_sim_camera, the thermal world of `inspector sim`); detection, localization,
    # guidance and the radiometric patches run on its frames, against real PX4
    import csv

    from sitl.thermal import read_defects_csv
    from tests.test_mission_thermal import _thermal_mission

    s, p, out = _fly_on_px4(tmp_path, _thermal_mission(tmp_path / "m", camera="thermal", cols=10))
    assert s["landed"] is True and s["outcome"] == "completed", (s["outcome"], s.get("events_tail"), p.stderr[-2000:])
    assert s["modules_with_verified_patch"] >= 0.95 * s["modules_total"], coverage_failure(out, s)
    assert s["modules_with_wrong_patch"] == 0, coverage_failure(out, s)
    assert s["thermal_modules_with_patch"] >= 0.95 * s["modules_total"], s
    cam = json.loads((out / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (640, 512)  # the pipeline's camera is the thermal one
    defects = {d.module_id for d in read_defects_csv((out / "truth" / "defects.csv").read_text())}
    with open(out / "thermal_patches.csv") as fh:
        rows = sorted(csv.DictReader(fh), key=lambda r: int(r["rank"]))
    assert {r["module_id"] for r in rows[:len(defects)]} == defects, [(r["module_id"], r["delta_max_k"]) for r in rows[:6]]
    assert s["setpoint_rate_hz"] >= 19.0, s
    assert not missing_files(out), missing_files(out)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]

"""End-to-end closed-loop missions on the embedded simulator process (no mocks: the CLI starts
the simulator, MAVSDK flies it over UDP, the sim camera renders the truth, the edge detector
and the real association/localizer close the loop)."""

from __future__ import annotations

import json

import pytest

from tests.mission_helpers import coverage_failure, missing_files, run_sim, short_mission

pytestmark = pytest.mark.timeout(600)


@pytest.mark.slow
def test_short_mission_closed_loop_meets_acceptance(tmp_path):
    mission = short_mission(tmp_path / "m")
    out = tmp_path / "run"
    rc, s, log = run_sim(mission, out)
    assert s, log[-3000:]
    assert not missing_files(out), missing_files(out)
    assert s["landed"] is True, s["outcome"]
    assert s["outcome"] == "completed"
    assert s["coverage"] >= 0.99, coverage_failure(out, s)
    # every counted patch shows the module it claims (checked against the renderer's truth)
    assert s["modules_with_verified_patch"] >= 0.99 * s["modules_total"], coverage_failure(out, s)
    assert s["association_id_accuracy"] >= 0.9, s
    assert s["standoff_rms_m"] <= 0.3, s
    assert s["view_angle_err_p95_deg"] <= 3.0, s
    assert s["setpoint_rate_hz"] >= 19.0, s
    assert s["setpoint_gap_p99_s"] <= 0.1, s
    # the model is offset by 2 m and GNSS is biased: without vision the standoff would be off
    assert s["standoff_rms_gnss_only_m"] > 2.0 * s["standoff_rms_m"], s
    # the row check at the anchor kept the (right) row: the normal mission is not shifted
    assert [(c["row"], c["shift"]) for c in s["row_checks"]] == [(1, 0)], s["row_checks"]
    assert s["row_checks"][0]["frames"] >= 2, s["row_checks"]
    # a completed mission flies the plan's return (level at the row end's height) and lands; RTL is the failsafe
    events = (out / "events.log").read_text()
    assert "planned return: level at z =" in events and "above home: landing" in events, events[-2000:]
    assert "returning to launch" not in events
    assert s["flown_by_phase_m"]["return"] > 0.0 and s["flown_distance_m"] > 0.0
    assert rc == 0
    cov = json.loads((out / "coverage.geojson").read_text())
    assert len(cov["features"]) == s["modules_total"]
    assert (out / "patches").is_dir() and any((out / "patches").iterdir())


def test_bad_mission_rejected_before_takeoff(tmp_path):
    mission = short_mission(tmp_path / "m")
    bad = mission.read_text().replace("standoff_m = 12.0", "standoff_m = -3.0")
    mission.write_text(bad)
    rc, s, log = run_sim(mission, tmp_path / "run", timeout_s=60)
    assert rc == 1
    assert "planner.standoff_m = -3.0" in log
    assert "Traceback" not in log
    assert not (tmp_path / "run").exists()  # nothing was started


def test_bad_plant_rejected_before_takeoff(tmp_path):
    mission = short_mission(tmp_path / "m")
    plant = tmp_path / "m" / "short.geojson"
    doc = json.loads(plant.read_text())
    doc["features"][3]["properties"]["tilt_deg"] = "abc"
    plant.write_text(json.dumps(doc))
    rc, s, log = run_sim(mission, tmp_path / "run", timeout_s=60)
    assert rc == 1
    assert "tilt_deg" in log and "short.geojson" in log
    assert "Traceback" not in log
    assert not (tmp_path / "run").exists()


def test_unknown_fault_rejected_before_takeoff(tmp_path):
    mission = short_mission(tmp_path / "m")
    rc, s, log = run_sim(mission, tmp_path / "run", "--fault", "meteor:3@5", timeout_s=60)
    assert rc == 1 and "unknown kind 'meteor'" in log
    assert not (tmp_path / "run").exists()

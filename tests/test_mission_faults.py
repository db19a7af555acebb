"""Fault injection during the closed-loop row (short mission, embedded simulator process).

Each test flies the short mission with one fault timed after the row inspection started and
checks that the flight ends in a safe state (landed and disarmed) with a complete run folder,
and that the application reacted the way DESIGN.md says. Each flight takes about a minute,
so they are marked slow (still part of `make test`).
"""

from __future__ import annotations

import pytest

from tests.mission_helpers import missing_files, run_sim, short_mission

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

# fault spec, words the events log must contain, outcome prefix expected
CASES = {
    # the app lands after 5 s without GNSS, unless the autopilot's position-loss failsafe lands first
    "gnss_loss": ("gnss_off@3", ("GNSS lost",), ("land", "autopilot: the autopilot left offboard: mode LAND")),
    "gnss_jump_5m": ("gnss_jump:5@3", ("FAULT gnss_jump",), None),
    "link_loss_3s": ("link_loss:3@3", ("no telemetry",), None),
    "camera_stall_2s": ("camera_stall:2@3", ("camera stalled",), None),
    "vision_loss": ("vision_loss:8@3", ("vision pose lost", "continuing the row on GNSS"), None),
    "app_stall_1s": ("app_stall:1@3", ("FAULT app_stall", "event loop stalled"), None),
    "gust_8m_s": ("gust:8@3", ("FAULT gust",), None),
    "low_battery": ("battery_low@3", ("battery",), ("rtl", "autopilot: the autopilot left offboard: mode RETURN_TO_LAUNCH")),
}


@pytest.mark.parametrize("name", list(CASES))
def test_fault_ends_safe_with_complete_run_folder(tmp_path, name):
    spec, words, outcome = CASES[name]
    mission = short_mission(tmp_path / "m", cols=10)
    out = tmp_path / "run"
    rc, s, log = run_sim(mission, out, "--fault", spec)
    assert s, log[-3000:]
    assert s["landed"] is True, (s["outcome"], s["events_tail"])
    assert not missing_files(out), missing_files(out)
    assert s["faults"] == [spec]
    events = (out / "events.log").read_text()
    for w in words:
        assert w in events, (w, events[-2500:])
    if outcome is not None:
        assert s["outcome"].startswith(outcome), s["outcome"]
        assert s["success"] is False
        assert rc == 1  # the mission did not finish: not a success
    else:
        # the mission survives the fault: the row is finished and covered
        assert s["outcome"] == "completed", s["outcome"]
        assert s["modules_with_verified_patch"] >= 0.9 * s["modules_total"], s

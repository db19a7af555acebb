"""Fault injection during the closed-loop row (short mission, embedded simulator process).

Each flight ends in a safe state (landed and disarmed) with a complete run folder, and the
application reacted the way DESIGN.md says (its events.log names the reaction). The faults the
mission survives are flown three to a flight, 6-7 s apart along a longer bench, so the file stays
within a few minutes of wall time; the two that end the mission fly alone.
"""

from __future__ import annotations

import pytest

from tests.mission_helpers import coverage_failure, missing_files, run_sim, short_mission

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

# name: (fault specs, words the events log must contain, accepted outcome prefixes or None = completed)
CASES = {
    # camera stall 2 s: hold, then the LK tracks are dropped and the ids re-anchored (no id shift);
    # application stall 1 s: the safety loop sees its own tick gap; gust 8 m/s
    "camera_stall_2s+app_stall_1s+gust_8m_s": (
        ("camera_stall:2@3", "app_stall:1@10", "gust:8@16"),
        ("camera stalled", "FAULT app_stall", "event loop stalled", "FAULT gust"), None),
    # GNSS jump 5 m: the vision offset re-locks; link loss 3 s: PX4-like offboard loss -> HOLD,
    # offboard re-entered; vision loss 6 s: hold, then the row continues on GNSS
    "gnss_jump_5m+link_loss_3s+vision_loss_6s": (
        ("gnss_jump:5@3", "link_loss:3@9", "vision_loss:6@16"),
        ("FAULT gnss_jump", "no telemetry", "re-entering offboard", "vision pose lost",
         "continuing the row on GNSS"), None),
    # the app lands after 5 s without GNSS, unless the autopilot's position-loss failsafe lands first
    "gnss_loss": (("gnss_off@3",), ("GNSS lost",),
                  ("land", "autopilot: the autopilot left offboard: mode LAND")),
    "low_battery": (("battery_low@3",), ("battery",),
                    ("rtl", "autopilot: the autopilot left offboard: mode RETURN_TO_LAUNCH")),
}


@pytest.mark.parametrize("name", list(CASES))
def test_fault_ends_safe_with_complete_run_folder(tmp_path, name):
    specs, words, outcome = CASES[name]
    mission = short_mission(tmp_path / "m", cols=10 if outcome else 18)
    out = tmp_path / "run"
    args = [a for spec in specs for a in ("--fault", spec)]
    rc, s, log = run_sim(mission, out, *args)
    assert s, log[-3000:]
    assert s["landed"] is True, (s["outcome"], s["events_tail"])
    assert not missing_files(out), missing_files(out)
    assert s["faults"] == list(specs)
    events = (out / "events.log").read_text()
    for w in words:
        assert w in events, (w, events[-2500:])
    if outcome is not None:
        assert s["outcome"].startswith(outcome), s["outcome"]
        assert s["success"] is False
        assert rc == 1  # the mission did not finish: not a success
    else:
        # the mission survives the faults: the row is finished and covered with the right ids
        assert s["outcome"] == "completed", s["outcome"]
        assert s["modules_with_verified_patch"] >= 0.95 * s["modules_total"], coverage_failure(out, s)
        # no saved patch shows another module than it claims (the id accuracy over all frames also
        # counts the anchor phase before the confirmation, where a restarted search may fix ids)
        assert s["modules_with_wrong_patch"] == 0, s

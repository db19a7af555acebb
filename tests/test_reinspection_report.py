"""The re-inspection's report section and the flown full-row comparison (`inspector sim --modules
--full-row-run RUN`): figures from the summary fields, errors naming the file and the field."""

from __future__ import annotations

import json

import pytest

from inspector.commands.sim import full_row_flown_distance_m
from inspector.errors import InspectorError
from inspector.mission.report import REINSPECTION_HEADING, reinspection_lines, replace_reinspection_section

RI = {"targets": 2, "closeups_planned": 2, "closeups_saved": 2, "closeups_verified": 1,
      "segments": [{"index": 0, "row": 1, "benches": [5, 6], "anchor_type": "bench_gap", "anchor_benches": [5, 6]}],
      "closeups": [{"module_id": "1-6-0-5", "state": "done", "saved": True, "gsd_mm_px": 4.54, "view_angle_deg": 3.9,
                    "verified": True},
                   {"module_id": "1-3-0-3", "state": "done", "saved": True, "gsd_mm_px": 4.4, "view_angle_deg": 9.0,
                    "verified": False}],
      "plan_distance_m": 256.9, "flown_distance_m": 269.7, "full_row_plan_distance_m": 533.3, "plan_ratio": 0.482,
      "flown_ratio_to_full_row_plan": 0.506, "full_row_run": "runs/full", "full_row_flown_distance_m": 548.8,
      "flown_ratio_to_full_row_flown": 0.491}


def test_reinspection_section_has_the_figures():
    text = "\n".join(reinspection_lines(RI))
    assert "**2 / 2**" in text and "verified by the truth: **1**" in text
    assert "| 1 | 1 | 5, 6 | bench_gap 5/6 |" in text
    assert "| 1-3-0-3 | done | True | 4.40 | 9.0 | False |" in text
    timeout = {**RI["closeups"][1], "state": "timeout", "saved": False, "gsd_mm_px": float("nan"),
               "view_angle_deg": float("nan")}
    assert "| 1-3-0-3 | timeout | False | - | - | False |" in "\n".join(reinspection_lines({**RI, "closeups": [timeout]}))
    assert "| planned | 256.9 m | 533.3 m | 0.482 |" in text
    assert "| 269.7 m | 548.8 m | 0.491 |" in text and "runs/full" in text
    # without a flown full-row run (or the truth: `inspector fly`) the rows it needs are left out
    bare = {k: v for k, v in RI.items() if k not in ("closeups", "closeups_verified", "full_row_flown_distance_m")}
    text = "\n".join(reinspection_lines(bare))
    assert "verified" not in text and "548.8" not in text and "| 269.7 m | 533.3 m | 0.506 |" in text


def test_section_replaced_in_place(tmp_path):
    (tmp_path / "report.md").write_text("# Mission report\n\nFaults: none\n\n![report](report.png)\n\n## Events\n")
    replace_reinspection_section(tmp_path, {**RI, "flown_distance_m": 1.0})
    replace_reinspection_section(tmp_path, RI)
    text = (tmp_path / "report.md").read_text()
    assert text.count(REINSPECTION_HEADING) == 1 and "| 1.0 m" not in text and "269.7 m" in text
    assert text.index("Faults") < text.index(REINSPECTION_HEADING) < text.index("![report]") < text.index("## Events")


def test_full_row_run_read_and_rejected(tmp_path):
    good = tmp_path / "full"
    good.mkdir()
    (good / "summary.json").write_text(json.dumps({"flown_distance_m": 548.8, "outcome": "completed"}))
    assert full_row_flown_distance_m(good) == (str(good), 548.8)
    with pytest.raises(InspectorError, match="does not exist"):
        full_row_flown_distance_m(tmp_path / "nothing")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.json").write_text(json.dumps({"flown_distance_m": "far"}))
    with pytest.raises(InspectorError, match=r"summary.json: flown_distance_m = 'far'"):
        full_row_flown_distance_m(bad)
    ri = tmp_path / "ri"
    ri.mkdir()
    (ri / "summary.json").write_text(json.dumps({"flown_distance_m": 270.0, "reinspection": {}}))
    with pytest.raises(InspectorError, match="re-inspection"):
        full_row_flown_distance_m(ri)
    (bad / "summary.json").write_text("{not json")
    with pytest.raises(InspectorError, match="not readable JSON"):
        full_row_flown_distance_m(bad)

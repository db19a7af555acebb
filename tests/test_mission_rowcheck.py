"""The row check at the main mission's anchor (inspector/mission/row_check.py, `AnchorRowCheck`):
a flight whose GNSS + model error across the rows exceeds half the row pitch, and the step's
skip without a gimbal."""

from __future__ import annotations

import asyncio
import logging
import types

import pytest

from inspector.errors import InspectorError
from inspector.mission.row_check import AnchorRowCheck
from inspector.plant import LayoutSpec, generate_layout
from tests.mission_helpers import coverage_failure, run_sim, short_mission

pytestmark = pytest.mark.timeout(600)


@pytest.mark.slow
def test_row_check_moves_the_ids_to_the_row_really_seen(tmp_path):
    # short plant (7.5 m row pitch), [sim] seed = 2: a 4.9 m GNSS bias on top of the 2 m model offset,
    # the anchor association usually labels row 0 as row 1 (measured before the check: the flight
    # completed with 0/24 verified, 24/24 patches under the wrong row's ids, id accuracy 0.0)
    mission = short_mission(tmp_path / "m", seed=2)
    out = tmp_path / "run"
    rc, s, log = run_sim(mission, out)
    assert s, log[-3000:]
    assert s["landed"] is True and s["outcome"] == "completed", s.get("outcome")
    chk = s["row_checks"]
    assert len(chk) == 1 and chk[0]["row"] == 1 and chk[0]["frames"] >= 2, chk
    ev = (out / "events.log").read_text()
    assert ev.index("row 1 row check") < ev.index("state -> inspect")
    if chk[0]["shift"] == 0:
        # the anchor can also land on the right row (a fresh-clone CI run: after the bounded search
        # the bench end was associated on row 1, vision offset [3.9, -4.2, 1.0] m): then the check
        # must keep it, and the truth says every id was right from the anchor on
        assert s["provisional_id_accuracy"] >= 0.99, (chk, s["provisional_id_accuracy"])
    else:
        assert chk[0]["shift"] == -1, chk  # the ids moved to row 0, the row in view
        assert "row 1 row check: the association labelled row 0 as row 1" in ev
        # the anchor's ids, marked provisional until the check, were the neighbouring row's
        assert s["provisional_id_accuracy"] < 0.5, (chk, s["provisional_id_accuracy"])
    # from the check on the ids are final, and right
    assert s["association_id_accuracy"] >= 0.99, (chk, s["association_id_accuracy"])
    assert s["modules_with_verified_patch"] >= 0.95 * s["modules_total"], coverage_failure(out, s)
    assert s["modules_with_wrong_patch"] == 0, coverage_failure(out, s)


class _Ctl:
    """What `AnchorRowCheck.run` reads (and writes) of a MissionController before it skips."""

    def __init__(self):
        self._fixed_mount = True
        self.events = []
        self.sh = None
        self.pipeline = types.SimpleNamespace(ids_provisional=True)

    def event(self, text, level=logging.INFO):
        self.events.append((text, level))


class _Row:
    row, yaw_deg, gimbal_pitch_deg, anchor_view_m = 1, 0.0, -57.0, (0.0, -12.0, 12.0)


def test_row_check_skipped_without_a_gimbal():
    plant = generate_layout(LayoutSpec(benches_cols=((4,), (4,), (4,)), lines_per_bench=2, row_pitch_m=7.5),
                            "rc", (14.0, 50.0, 300.0))
    ctl, rec = _Ctl(), {"row": 1}
    assert asyncio.run(AnchorRowCheck(plant).run(ctl, _Row(), "row 1 row check", rec)) is True
    assert rec["shift"] == 0 and rec["frames"] == 0 and "cannot tilt" in rec["reason"], rec
    assert len(ctl.events) == 1 and "row 1 row check: skipped (no gimbal" in ctl.events[0][0]
    assert ctl.events[0][1] == logging.WARNING
    assert ctl.pipeline.ids_provisional is False  # nothing will check the ids: they are final


@pytest.mark.parametrize("kw", [{"tilts_deg": ()}, {"tilts_deg": (-50.0,)}, {"frames": 0}, {"tilt_s": 0.0}])
def test_row_check_parameters_validated(kw):
    plant = generate_layout(LayoutSpec(benches_cols=((4,),), lines_per_bench=2), "rc", (14.0, 50.0, 300.0))
    with pytest.raises(InspectorError, match="AnchorRowCheck"):
        AnchorRowCheck(plant, **kw)

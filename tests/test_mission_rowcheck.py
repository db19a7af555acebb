"""The row check at the main mission's anchor (inspector/mission/row_check.py, `AnchorRowCheck`):
a flight whose GNSS + model error across the rows exceeds half the row pitch, and the step's
skip without a gimbal."""

from __future__ import annotations

import asyncio
import logging
import types

import numpy as np
import pytest

from inspector.errors import InspectorError
from inspector.mission.controller import ControllerParams
from inspector.mission.guidance import RateLimiter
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
        # the bench end was associated on row 1, vision offset [3.9, -4.2, 1.0] m; another, stop 14,
        # returned there because the 6.4 m offset was beyond the 6 m budget, before
        # `_anchor_accept`): then the check must keep it, and the truth says every id was right from
        # the anchor on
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


@pytest.mark.parametrize("kw", [{"tilts_deg": ()}, {"tilts_deg": (-50.0,)}, {"frames": 0}, {"tilt_s": 0.0},
                                {"widen_factor": 0.5}])
def test_row_check_parameters_validated(kw):
    plant = generate_layout(LayoutSpec(benches_cols=((4,),), lines_per_bench=2), "rc", (14.0, 50.0, 300.0))
    with pytest.raises(InspectorError, match="AnchorRowCheck"):
        AnchorRowCheck(plant, **kw)


def _hyp(shift, hit, predicted=200):
    from inspector.mission.row_check import RowHypothesis
    from inspector.types import Pose

    return RowHypothesis(shift, Pose(np.eye(3), np.zeros(3)), np.zeros(3), predicted, hit, predicted, hit)


@pytest.mark.parametrize("scores, doubt, shift", [
    ((0.74, 0.785, 0.46), True, 0),  # the flight test's ambiguous case: kept, but in doubt -> a second sweep
    ((0.73, 0.86, 0.45), False, -1),  # clear: moved
    ((0.85, 0.70, 0.40), False, 0),  # clear: kept
    ((0.80, 0.80, 0.40), False, 0),  # a tie is no evidence against the association
])
def test_row_check_doubt_and_decision(scores, doubt, shift):
    from inspector.mission.row_check import RowCheck

    plant = generate_layout(LayoutSpec(benches_cols=((4,), (4,), (4,)), lines_per_bench=2, row_pitch_m=7.5),
                            "rc", (14.0, 50.0, 300.0))
    chk = RowCheck(plant, None, 1)
    cur, minus, plus = scores
    hyps = [_hyp(-1, round(200 * minus)), _hyp(0, round(200 * cur)), _hyp(1, round(200 * plus))]
    assert [round(h.score, 3) for h in hyps] == [minus, cur, plus]
    assert chk.in_doubt(hyps) is doubt
    assert chk.decide(hyps).shift == shift


class _CheckWorld:
    """A hovering vehicle for `AnchorRowCheck.run` and `MissionController._confirm_anchor`: the GNSS
    camera position `g` flies towards the controller's own setpoint (`MissionController._setpoint`:
    the rate-limited target in the model frame less the vision offset, home at the origin) at
    `speed_m_s`; the camera really is at g + `true_offset_m`; the gimbal turns at `gimbal_deg_s`. Every
    `frame_s` a frame is rendered from the true pose: the plant's module centres seen with 80 % recall
    and 1 px noise."""

    def __init__(self, plant, cam, frame_a, gnss_m, true_offset_m, offset_m, pitch_deg=-59.0,
                 speed_m_s=3.0, gimbal_deg_s=10.0, frame_s=0.05, seed=5):
        self.plant, self.cam = plant, cam
        self.g = np.asarray(gnss_m, float).copy()
        self.true_off = np.asarray(true_offset_m, float)
        self.off = np.asarray(offset_m, float).copy()
        self.pitch = self.cmd_pitch = float(pitch_deg)
        self.speed, self.gimbal_rate, self.frame_s = speed_m_s, gimbal_deg_s, frame_s
        self.rng = np.random.default_rng(seed)
        self.path_m, self.hist, self.frame = 0.0, [], 0
        self.t = 0.0
        # the controller's setpoint rate limiter (model frame), last at the anchor view point
        self.limiter = RateLimiter(speed_m_s)
        self.limiter(self.t, np.asarray(gnss_m, float))
        self._tick()
        ids, px, wld = frame_a
        self.sh = types.SimpleNamespace(abort=None, target_model_m=None, last_result=None, yaw_deg=0.0,
                                        gimbal_pitch_deg=self.pitch, phase="anchor", follower=None,
                                        setpoint_offset_m=None, results=None)
        self.ctl = None
        est = types.SimpleNamespace(status="pnp")
        r = types.SimpleNamespace(frame=0, t_s=self.t, estimate=est, plausible=True, cam_vehicle_m=self.g.copy())
        self.sh.last_result = r
        loc = types.SimpleNamespace(telemetry_to_model=self._tel_to_model)
        self.pipeline = types.SimpleNamespace(
            cam=cam, frame_hook=None, localizer=loc, _ref=None, _anchored=False, max_offset_m=6.0,
            ids_provisional=True, start_row=lambda rp, init: None, confirm_anchor=lambda: None,
            last_association=types.SimpleNamespace(frame=0, module_ids=tuple(ids), image_px=px, world_m=wld))

    def _tel_to_model(self, tel):
        from inspector.camera import camera_rotation_from_gimbal

        return tel.pos, None, camera_rotation_from_gimbal(0.0, tel.gimbal_pitch_deg)

    def _tick(self):
        self.hist.append((self.t, self.g.copy(), self.pitch))

    def at(self, t_s):
        t, g, p = min(self.hist, key=lambda h: abs(h[0] - t_s))
        return types.SimpleNamespace(t_s=t, pos=g, gimbal_pitch_deg=p)

    def displacement_enu_m(self, t0_s, t1_s):
        return self.at(t1_s).pos - self.at(t0_s).pos

    def step(self, dt):
        from inspector.mission.controller import MissionController

        self.t += dt
        sp = MissionController._setpoint(self.ctl, self.t) if self.ctl is not None else None
        if sp is not None:  # vehicle NED -> the GNSS (vehicle) frame, ENU
            d = np.array([sp.east_m, sp.north_m, -sp.down_m]) - self.g
            n = float(np.linalg.norm(d))
            move = d if n <= self.speed * dt else d / n * self.speed * dt
            self.g = self.g + move
            self.path_m += float(np.linalg.norm(move))
        dp = self.cmd_pitch - self.pitch
        self.pitch += float(np.clip(dp, -self.gimbal_rate * dt, self.gimbal_rate * dt))
        self._tick()

    def render(self):
        from inspector.camera import camera_rotation_from_gimbal, project_points
        from inspector.types import Pose

        pose = Pose(camera_rotation_from_gimbal(0.0, self.pitch), self.g + self.true_off)
        uv, depth = project_points(self.cam, pose, self.plant.centers_m)
        vis = (depth > 0) & (uv[:, 0] > 0) & (uv[:, 0] < self.cam.width) & (uv[:, 1] > 0) & (uv[:, 1] < self.cam.height)
        keep = vis & (self.rng.random(len(vis)) > 0.2)
        c = uv[keep] + self.rng.normal(0.0, 1.0, (int(keep.sum()), 2))
        return types.SimpleNamespace(modules=[types.SimpleNamespace(center_px=x) for x in c])

    def controller(self):
        from inspector.mission.controller import ControllerParams

        w = self

        class Offset:
            offset_m = property(lambda s: w.off)

            def reset(self, off):
                w.off = np.asarray(off, float).copy()

        async def set_gimbal(pitch, yaw):
            w.cmd_pitch = float(pitch)

        from inspector.mission.controller import MissionController

        ctl = types.SimpleNamespace(sh=self.sh, pipeline=self.pipeline, tel_hist=self, _fixed_mount=False,
                                    _limiter=self.limiter, home_model_m=np.zeros(3),
                                    p=ControllerParams(), offset=Offset(), events=[],
                                    vehicle=types.SimpleNamespace(set_gimbal=set_gimbal))
        ctl.offset_now = lambda: w.off
        ctl.cam_vehicle_now = lambda: w.g.copy()
        ctl.event = lambda text, level=logging.INFO: ctl.events.append(text)
        ctl.start_association = lambda rp, init: None
        ctl._abort = lambda action, reason: setattr(w.sh, "abort", action)
        for name in ("_confirm_anchor_held", "release_setpoint_offset", "_settle_at", "_vehicle_dist_to"):
            setattr(ctl, name, types.MethodType(getattr(MissionController, name), ctl))
        self.ctl = ctl
        return ctl

    async def run(self, check, rp, stay, confirm=None):
        """`confirm(ctl)` when given (the anchor confirmation: its frames set the offset `confirm_offset_m`
        at the first one, as the offset estimator's first measurement), the check, then the settle on the
        anchor view point with the offset it leaves (`MissionController._settle_at`, as the re-inspection's
        segment does); the flown path during the confirmation is ``self.path_confirm_m`` [m]."""
        ctl, rec = self.controller(), {}
        dt = 0.01

        async def world():
            next_frame = 0.0
            while True:
                await asyncio.sleep(dt)
                self.step(dt)
                if self.t >= next_frame:
                    next_frame = self.t + self.frame_s
                    self.frame += 1
                    tel = self.at(self.t)
                    if self.pipeline.frame_hook is not None:
                        self.pipeline.frame_hook.last = (self.frame, self.t, self.render(), tel)
                    r = types.SimpleNamespace(
                        frame=self.frame, t_s=self.t, estimate=types.SimpleNamespace(status="pnp"), plausible=True,
                        cam_vehicle_m=self.g.copy(), bench_end=True)
                    self.sh.last_result = r
                    if self.sh.results is not None:  # the anchor association: frame A is its latest frame
                        self.off = np.asarray(self.confirm_offset_m, float).copy()
                        self.pipeline.last_association.frame = self.frame
                        if self.sh.results.full():
                            self.sh.results.get_nowait()
                        self.sh.results.put_nowait(r)

        task = asyncio.ensure_future(world())
        try:
            if confirm is not None:
                assert await confirm(ctl)
                self.path_confirm_m = self.path_m
            assert await check.run(ctl, rp, "segment 1 row check", rec, stay=stay)
            assert await ctl._settle_at(np.asarray(rp.anchor_view_m, float), ctl.p.settle_speed_m_s)
        finally:
            task.cancel()
        return rec, ctl


@pytest.mark.parametrize("stay", [True, False])
def test_row_check_from_where_the_anchor_was_confirmed(stay):
    # PPA2 in the sim (seed 2): the vehicle reaches the segment's anchor view point by GNSS; the camera
    # really is (4.3, -4.8) m off (GNSS bias + model offset), the anchor association labels row 0 as
    # row 1 and its offset (4.3, +2.65) m is one row pitch off. Settling on the anchor view point before
    # the check flew the vehicle to row 0's view point (5.0 m) and, once corrected, to row 1's (7.45 m
    # across). Checked where it is (`stay`), the vehicle flies once, to row 1's view point.
    from tests.test_mission_reinspect import _row_check_scene

    true_off = np.array([4.3, -4.8, 0.0])
    plant, cam, pos, r_a, ids, px, wld, _ = _row_check_scene(3, 1, 1, back_m=7.7 + 4.8)
    anchor = pos - true_off  # the planned view point (7.7 m in front of row 1); GNSS puts the camera on it
    ctr = plant.centers_m
    pitch_row = np.array([0.0, ctr[plant.index("1-0-0-0")][1] - ctr[plant.index("0-0-0-0")][1], 0.0])
    wrong_off = true_off + pitch_row  # the offset of the labelling one row off
    # the vehicle arrived on the anchor view point by GNSS (offset 0); the anchor confirmation has just
    # set the offset of the labelling one row off, and the target is still the anchor view point
    w = _CheckWorld(plant, cam, (ids, px, wld), anchor, true_off, wrong_off)
    w.sh.target_model_m = anchor
    rp = types.SimpleNamespace(row=1, yaw_deg=0.0, gimbal_pitch_deg=-59.0, anchor_view_m=tuple(anchor))
    check = AnchorRowCheck(plant, reseed_s=1.0)
    rec, ctl = asyncio.run(w.run(check, rp, stay))
    assert rec["shift"] == -1 and rec["frames"] >= 4, (rec, ctl.events)
    assert rec["scores"][-1] > rec["scores"][0] + 0.1, rec
    # the checked offset is the true one, and the vehicle ends on row 1's view point (the truth)
    assert np.linalg.norm(w.off - true_off) < 0.5, w.off
    assert np.linalg.norm(w.g + true_off - anchor) < 0.5
    direct = float(np.linalg.norm(true_off))  # 6.45 m
    if stay:
        assert w.path_m < direct + 0.5, (w.path_m, direct)
    else:  # the step as the main mission runs it, after its settle: the vehicle chases the unchecked anchor
        assert w.path_m > direct + 2.0, (w.path_m, direct)


@pytest.mark.parametrize("held", [True, False])
def test_anchor_confirmation_holds_the_gnss_arrival_point(held):
    # PPA2 in the sim (seed 2), the re-inspection's segment 1: the vehicle arrives on the anchor view point
    # by GNSS (offset 0); the anchor association labels row 0 as row 1 and its first accepted pose sets
    # the offset one row pitch off. Steering under that offset during the confirmation flew the vehicle
    # towards the unchecked view point (flight: 3.3 m, then back after the check). Held (`_confirm_anchor`
    # keeps the arrival's offset in the setpoints), it stays on the arrival point until confirmed, and
    # confirmation, row check and settle together fly once, straight to row 1's view point.
    from inspector.mission.controller import MissionController
    from inspector.mission.inspection import AnchorConfirmation
    from tests.test_mission_reinspect import _row_check_scene

    true_off = np.array([4.3, -4.8, 0.0])
    plant, cam, pos, r_a, ids, px, wld, _ = _row_check_scene(3, 1, 1, back_m=7.7 + 4.8)
    anchor = pos - true_off
    ctr = plant.centers_m
    pitch_row = np.array([0.0, ctr[plant.index("1-0-0-0")][1] - ctr[plant.index("0-0-0-0")][1], 0.0])
    w = _CheckWorld(plant, cam, (ids, px, wld), anchor, true_off, np.zeros(3))
    w.confirm_offset_m = true_off + pitch_row  # the labelling one row off (5.0 m)
    w.sh.target_model_m = anchor
    rp = types.SimpleNamespace(row=1, yaw_deg=0.0, gimbal_pitch_deg=-59.0, anchor_view_m=tuple(anchor),
                               start_m=tuple(anchor), end_m=tuple(anchor + np.array([30.0, 0.0, 0.0])),
                               speed_m_s=3.0)
    confirm = MissionController._confirm_anchor  # the re-inspection's segments hold, the main mission's rows steer
    # 8 frames for the confirmation (0.4 s; the flight took 1.4-2.1 s), as far as the vehicle could fly
    conf = AnchorConfirmation(8)
    check = AnchorRowCheck(plant, reseed_s=1.0)
    if held:
        rec, ctl = asyncio.run(w.run(check, rp, True,
                                     confirm=lambda c: confirm(c, rp, anchor, conf, "end", "bench end", "row 1",
                                                               hold_arrival=True)))
        assert conf.confirmed and w.sh.setpoint_offset_m is None  # released
        assert w.path_confirm_m < 0.05, w.path_confirm_m
        assert rec["shift"] == -1 and np.linalg.norm(w.off - true_off) < 0.5, (rec, w.off)
        assert np.linalg.norm(w.g + true_off - anchor) < 0.5
        assert w.path_m < float(np.linalg.norm(true_off)) + 0.5, w.path_m
    else:  # the confirmation steering under the offset it builds: it flies towards row 0's view point
        async def only_confirm():
            w.controller()
            task = asyncio.ensure_future(_fly(w))
            try:
                assert await confirm(w.ctl, rp, anchor, conf, "end", "bench end", "row 1")
            finally:
                task.cancel()
        asyncio.run(only_confirm())
        assert w.path_m > 1.0, w.path_m


async def _fly(w, dt=0.01):
    """The world of `_CheckWorld.run` without its steps: frames feed the confirmation, the vehicle flies."""
    while True:
        await asyncio.sleep(dt)
        w.step(dt)
        w.frame += 1
        if w.frame % 5 == 0 and w.sh.results is not None:
            w.off = np.asarray(w.confirm_offset_m, float).copy()
            if w.sh.results.full():
                w.sh.results.get_nowait()
            w.sh.results.put_nowait(types.SimpleNamespace(frame=w.frame, t_s=w.t, bench_end=True, plausible=True,
                                                          estimate=types.SimpleNamespace(status="pnp")))


def test_confirmation_search_moves_along_the_row_in_the_gnss_frame():
    # the anchor is not confirmed: the bounded search moves the vehicle +- anchor_search_m along the row
    # from its GNSS arrival point, whatever offset the unconfirmed association builds meanwhile
    from dataclasses import replace

    from inspector.mission.controller import MissionController
    from inspector.mission.inspection import AnchorConfirmation
    from tests.test_mission_reinspect import _row_check_scene

    plant, cam, pos, r_a, ids, px, wld, _ = _row_check_scene(3, 1, 1, back_m=12.5)
    w = _CheckWorld(plant, cam, (ids, px, wld), pos, np.zeros(3), np.zeros(3))
    w.confirm_offset_m = np.array([4.3, 2.65, 0.9])
    w.sh.target_model_m = pos.copy()
    rp = types.SimpleNamespace(row=1, yaw_deg=0.0, gimbal_pitch_deg=-59.0, anchor_view_m=tuple(pos), start_m=tuple(pos),
                               end_m=tuple(pos + np.array([30.0, 0.0, 0.0])), speed_m_s=3.0)
    w.controller()
    w.ctl.p = replace(ControllerParams(), anchor_timeout_s=0.3, anchor_search_m=1.0, anchor_search_s=3.0)
    w.ctl.limiter = w.limiter
    never = AnchorConfirmation(3, accept=lambda r: False)
    path = []

    async def go():
        async def watch():
            while True:
                path.append(w.g.copy())
                await asyncio.sleep(0.02)
        tasks = [asyncio.ensure_future(_fly(w)), asyncio.ensure_future(watch())]
        try:
            return await MissionController._confirm_anchor(w.ctl, rp, pos, never, "end", "bench end", "row 1",
                                                           hold_arrival=True)
        finally:
            for t in tasks:
                t.cancel()

    assert asyncio.run(go()) is False and w.sh.abort == "rtl"
    d = np.asarray(path) - pos
    assert np.abs(d[:, 1:]).max() < 0.05, np.abs(d[:, 1:]).max()  # across the row and height: held
    assert d[:, 0].min() < -0.4 and d[:, 0].max() <= 1.0 + 0.05, (d[:, 0].min(), d[:, 0].max())  # along: the search


@pytest.mark.parametrize("hold_max_s", [12.0, 0.0])
def test_search_stops_where_the_bench_end_came_into_view(hold_max_s):
    # the bench end counts only within 0.1 m of 0.5 m behind the arrival point: passing it at the search
    # speed (0.5 m/s) with frames at 4 Hz gives 1-2 frames, fewer than 3; stopped where the first was
    # taken (the hold), the next frames count and the anchor is confirmed. Without holds (max 0 s) the
    # same search returns home: the case of the CI run that confirmed 2 frames while passing at 3 fps
    from dataclasses import replace

    from inspector.mission.controller import MissionController
    from inspector.mission.inspection import AnchorConfirmation
    from tests.test_mission_reinspect import _row_check_scene

    plant, cam, pos, r_a, ids, px, wld, _ = _row_check_scene(3, 1, 1, back_m=12.5)
    w = _CheckWorld(plant, cam, (ids, px, wld), pos, np.zeros(3), np.zeros(3))
    w.sh.target_model_m = pos.copy()
    rp = types.SimpleNamespace(row=1, yaw_deg=0.0, gimbal_pitch_deg=-59.0, anchor_view_m=tuple(pos), start_m=tuple(pos),
                               end_m=tuple(pos + np.array([30.0, 0.0, 0.0])), speed_m_s=3.0)
    w.controller()
    w.ctl.p = replace(ControllerParams(), anchor_timeout_s=0.3, anchor_search_m=1.0, anchor_search_s=6.0,
                      anchor_hold_s=1.0, anchor_hold_max_s=hold_max_s)
    w.ctl.limiter = w.limiter
    conf = AnchorConfirmation(3)
    in_view = []

    async def frames(frame_s=0.25):
        while True:
            await asyncio.sleep(frame_s)
            if w.sh.results is None:
                continue
            along_m = float((w.g - pos)[0])
            seen = abs(along_m + 0.5) <= 0.1
            in_view.append(seen)
            if w.sh.results.full():
                w.sh.results.get_nowait()
            w.sh.results.put_nowait(types.SimpleNamespace(frame=len(in_view), t_s=w.t, bench_end=seen, plausible=True,
                                                          cam_vehicle_m=w.g.copy(),
                                                          estimate=types.SimpleNamespace(status="pnp")))

    async def fly(dt=0.01):
        while True:
            await asyncio.sleep(dt)
            w.step(dt)

    async def go():
        tasks = [asyncio.ensure_future(fly()), asyncio.ensure_future(frames())]
        try:
            return await MissionController._confirm_anchor(w.ctl, rp, pos, conf, "end", "bench end", "row 1")
        finally:
            for t in tasks:
                t.cancel()

    ok = asyncio.run(go())
    assert sum(in_view) >= 1, in_view  # the search did pass the end
    if hold_max_s > 0:
        assert ok is True and conf.confirmed and w.sh.abort is None
        assert abs(float((w.g - pos)[0]) + 0.5) <= 0.1 + 0.05, w.g - pos  # stopped where the end is in view
    else:
        assert ok is False and w.sh.abort == "rtl" and not conf.confirmed


def test_row_reach_is_the_row_pitch():
    # three parallel rows, 7.5 m apart: a labelling one row off moves the offset by 7.5 m; an end
    # row has one neighbour, a plant of one row none
    plant = generate_layout(LayoutSpec(benches_cols=((4,), (6,), (4,)), lines_per_bench=2, row_pitch_m=7.5),
                            "rc", (14.0, 50.0, 300.0))
    chk = AnchorRowCheck(plant)
    for row in (0, 1, 2):
        assert chk.reach_m(row) == pytest.approx(7.5, abs=1e-6), row
    single = generate_layout(LayoutSpec(benches_cols=((4,),), lines_per_bench=2), "one", (14.0, 50.0, 300.0))
    assert AnchorRowCheck(single).reach_m(0) == 0.0


def _frame(offset_m, plausible: bool, status: str = "pnp"):
    from inspector.estimation.localizer import PoseEstimate
    from inspector.mission.inspection import FrameResult

    pose = types.SimpleNamespace(position_m=np.array([10.0, 0.0, 12.0]) + np.asarray(offset_m, float))
    est = PoseEstimate(0, 0.0, pose, None, None, 10, 1.0, status)
    return FrameResult(0, 0.0, est, 10, 10, True, "tracking", 0, np.array([10.0, 0.0, 12.0]), 1.0, 2.0,
                       plausible=plausible)


def test_anchor_accepts_offsets_beyond_the_budget_only_when_the_row_check_follows():
    from inspector.mission.controller import MissionController
    from inspector.mission.inspection import AnchorConfirmation

    plant = generate_layout(LayoutSpec(benches_cols=((4,), (4,), (4,)), lines_per_bench=2, row_pitch_m=7.5),
                            "rc", (14.0, 50.0, 300.0))
    ctl = types.SimpleNamespace(_row_check=AnchorRowCheck(plant), _fixed_mount=False,
                                p=types.SimpleNamespace(max_offset_m=6.0), gnss_jump_m=np.zeros(3))
    accept = MissionController._anchor_accept(ctl, _Row())
    beyond = _frame([4.2, -4.9, 0.9], plausible=False)  # 6.5 m: the right row under a 4.9 m GNSS bias
    assert accept(_frame([1.0, 1.0, 0.0], plausible=True))
    assert accept(beyond)
    assert not accept(_frame([4.2, -14.0, 0.9], plausible=False))  # 14.6 m > 6 + 7.5 m
    assert not accept(_frame([4.2, -4.9, 0.9], plausible=False, status="rejected"))
    conf = AnchorConfirmation(3, accept=accept)
    for _ in range(3):
        conf.update(beyond)
    assert conf.confirmed
    # no gimbal, or no row check: nothing will check the row, the budget holds
    for fixed, rc in ((True, ctl._row_check), (False, None)):
        ctl._fixed_mount, ctl._row_check = fixed, rc
        strict = MissionController._anchor_accept(ctl, _Row())
        assert not strict(beyond) and strict(_frame([1.0, 1.0, 0.0], plausible=True))
    conf = AnchorConfirmation(3)
    for _ in range(6):
        conf.update(beyond)
    assert not conf.confirmed


def test_segment_gap_confirmation_takes_the_controllers_acceptance():
    # the re-inspection's gap anchor as the row's bench end: PPA2 seed 2 labelled the right row with a
    # 6.1-6.2 m offset (budget 6 m); counted only when plausible, the segment searched along the row
    from dataclasses import replace

    from inspector.mission.controller import MissionController
    from inspector.mission.reinspect_flight import SegmentAnchorConfirmation

    plant = generate_layout(LayoutSpec(benches_cols=((4,), (4,), (4,)), lines_per_bench=2, row_pitch_m=7.5),
                            "rc", (14.0, 50.0, 300.0))
    ctl = types.SimpleNamespace(_row_check=AnchorRowCheck(plant), _fixed_mount=False,
                                p=types.SimpleNamespace(max_offset_m=6.0), gnss_jump_m=np.zeros(3))
    beyond = replace(_frame([4.0, -4.7, 0.9], plausible=False), gaps=((5, 6),))  # 6.2 m
    other_gap = replace(beyond, gaps=((4, 5),))
    far = replace(_frame([4.2, -14.0, 0.9], plausible=False), gaps=((5, 6),))  # beyond budget + row pitch
    conf = SegmentAnchorConfirmation(3, "bench_gap", (5, 6), accept=MissionController._anchor_accept(ctl, _Row()))
    for r in (other_gap, far, beyond, beyond):
        conf.update(r)
    assert not conf.confirmed and conf.count == 2
    conf.update(beyond)
    assert conf.confirmed
    plain = SegmentAnchorConfirmation(3, "bench_gap", (5, 6))  # without: plausible poses only
    for _ in range(6):
        plain.update(beyond)
    assert not plain.confirmed


def test_row_check_widens_the_budget_for_a_checked_right_row():
    # the anchor labelled the right row, but GNSS bias + model offset (6.45 m) exceed the 6 m budget:
    # its poses were implausible, so the controller's offset is still ~0 (`_anchor_accept` let the
    # anchor count them). The check keeps the row and, the row now checked, makes its offset plausible
    # (the flight otherwise ignores every pose and returns after the vision-loss timeout)
    from tests.test_mission_reinspect import _row_check_scene

    true_off = np.array([4.3, -4.8, 0.0])
    plant, cam, pos, r_a, ids, px, wld, _ = _row_check_scene(3, 1, 0, back_m=7.7)
    anchor = pos - true_off
    w = _CheckWorld(plant, cam, (ids, px, wld), anchor, true_off, np.zeros(3))
    w.sh.target_model_m = anchor
    rp = types.SimpleNamespace(row=1, yaw_deg=0.0, gimbal_pitch_deg=-59.0, anchor_view_m=tuple(anchor))
    rec, ctl = asyncio.run(w.run(AnchorRowCheck(plant, reseed_s=1.0), rp, True))
    assert rec["shift"] == 0 and rec["frames"] >= 4, (rec, ctl.events)
    assert np.linalg.norm(w.off - true_off) < 0.5, w.off
    assert ctl.p.max_offset_m == pytest.approx(np.linalg.norm(w.off) + 1.5, abs=1e-6), ctl.p.max_offset_m
    assert any("beyond the 6 m GNSS + model budget" in e for e in ctl.events), ctl.events

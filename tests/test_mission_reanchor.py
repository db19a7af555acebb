"""Re-anchoring the association mid-row from a predicted pose (after a camera stall or a long
vision loss the LK tracks cannot bridge): synthetic flights with neighbouring rows in view."""

import dataclasses

import numpy as np
import pytest

from inspector.types import Pose
from inspector.vision.association import AssociationParams, Associator
from inspector.mission.inspection import seed_association_from_pose
from tests import scenes


@pytest.fixture(scope="module")
def world():
    return scenes.make_plant(), scenes.small_camera()


def _score(plant, tf, a):
    centres = tf.visible_px.mean(axis=1)
    ok = bad = 0
    for ad in a.detections:
        if ad.module_id is None:
            continue
        j = int(np.argmin(np.linalg.norm(centres - np.asarray(ad.detection.center_px), axis=1)))
        if plant.ids[tf.visible_idx[j]] == ad.module_id:
            ok += 1
        else:
            bad += 1
    return ok, bad


def _shifted(pose: Pose, d_m) -> Pose:
    return Pose(pose.r_world_from_cam, pose.position_m + np.asarray(d_m, float))


def _fly_after_seed(plant, cam, pose_error_m, n=8, start_m=13.0, seed=5):
    """Fresh end-only associator mid-row (no end in view), seeded from a perturbed pose on the first
    frame; returns (tracks seeded, correct ids, wrong ids) over the following frames."""
    poses = scenes.flight_poses(plant, 1, start_m, 0.33, n, standoff_m=16, wobble_deg=0.5)
    assoc = Associator(plant, cam, 1, AssociationParams(direction=1, init="end"))
    rng = np.random.default_rng(seed)
    seeded = ok = bad = 0
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        img = scenes.render(plant, cam, pose, seed=k)
        dets = scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=0.04, n_false=2, cam=cam)
        a = assoc.update(k, k / 3.0, dets, img, None)
        if k == 0:
            assert a.status == "uninitialised"  # mid-bench: the associator alone cannot start
            seeded = seed_association_from_pose(assoc, a, _shifted(pose, pose_error_m))
            if not seeded:
                return 0, 0, 0
            continue
        o, b = _score(plant, tf, a)
        ok, bad = ok + o, bad + b
    return seeded, ok, bad


def test_seed_from_a_good_prediction_gives_correct_ids(world):
    plant, cam = world
    axis = plant.row_axis(1)
    seeded, ok, bad = _fly_after_seed(plant, cam, 0.25 * axis + np.array([0.0, 0.1, 0.15]))
    assert seeded >= 8
    assert ok >= 7 * 10 and bad == 0, (ok, bad)


def test_ambiguous_prediction_is_refused(world):
    plant, cam = world
    axis = plant.row_axis(1)
    w = float(np.median([m.width_m for m in plant.modules]))
    # half a column off along the row: the nearest module is no better than its neighbour
    seeded, ok, bad = _fly_after_seed(plant, cam, 0.5 * w * axis)
    assert seeded == 0


def test_initialised_associator_is_not_reseeded(world):
    plant, cam = world
    pose = scenes.flight_poses(plant, 1, -8.0, 0.33, 1, standoff_m=16)[0]
    assoc = Associator(plant, cam, 1, AssociationParams(direction=1, init="end"))
    tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
    dets = scenes.detections_from_truth(tf, np.random.default_rng(0), noise_px=1.0, cam=cam)
    a = assoc.update(0, 0.0, dets, scenes.render(plant, cam, pose), None)
    assert assoc.initialised  # the row start is in view
    before = dict(assoc.track_k)
    assert seed_association_from_pose(assoc, a, _shifted(pose, 3.0 * plant.row_axis(1))) == 0
    assert assoc.track_k == before


def test_dead_reckoning_integrates_velocity_not_position():
    from inspector.estimation.localizer import TelemetrySample
    from inspector.mission.inspection import TelemetryHistory

    h = TelemetryHistory()
    for i in range(201):  # 4 s at 50 Hz: north 0.8 m/s, then east 0.5 m/s; positions jump by 5 m halfway
        t = 100.0 + 0.02 * i
        vn, ve = (0.8, 0.0) if t < 102.0 else (0.0, 0.5)
        lat = 50.0 + (5e-5 if t >= 101.0 else 0.0)
        h.add(TelemetrySample(t, lat, 14.0, 300.0, vn, ve, 0.1, 0, 0, 0, 0, -30, 0))
    d = h.displacement_enu_m(100.5, 103.5)
    assert d is not None
    np.testing.assert_allclose(d, [0.5 * 1.5, 0.8 * 1.5, -0.1 * 3.0], atol=0.02)
    assert h.displacement_enu_m(90.0, 101.0) is None  # the history does not reach back that far


def test_pose_assignment_exposes_shifted_ids(world):
    """What the mission does after repeated PnP rejections: the ids of the tracks are compared
    with the ones the (dead-reckoned) pose gives; an injected 2-column shift disagrees everywhere."""
    from inspector.mission.inspection import pose_assignment

    plant, cam = world
    poses = scenes.flight_poses(plant, 1, -8.0, 0.33, 4, standoff_m=16)
    assoc = Associator(plant, cam, 1, AssociationParams(direction=1, init="end"))
    rng = np.random.default_rng(2)
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        dets = scenes.detections_from_truth(tf, rng, noise_px=1.0, cam=cam)
        a = assoc.update(k, k / 3.0, dets, scenes.render(plant, cam, pose, seed=k), None)
    assert assoc.initialised
    truth_ok = pose_assignment(assoc, a, poses[-1])
    common = [t for t in truth_ok if t in assoc.track_k]
    assert len(common) >= 8 and all(assoc.track_k[t] == truth_ok[t] for t in common)
    assoc.shift_ids(2)
    assert all(assoc.track_k[t] != truth_ok[t] for t in common)
    assert all(assoc.track_k[t][1] - truth_ok[t][1] == 2 for t in common)


def test_seed_only_associator_ignores_a_bench_end_in_view(world):
    """After a mid-row track loss the pipeline's fresh associator (init="none") must wait for the
    dead-reckoned seed even where a bench end is in view: a detected end a few metres into the row
    can be a column short (the end module missed on both lines), the seed is good to a fraction of
    a column."""
    plant, cam = world
    pose = scenes.flight_poses(plant, 1, -8.0, 0.33, 1, standoff_m=16)[0]
    tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
    dets = scenes.detections_from_truth(tf, np.random.default_rng(0), noise_px=1.0, cam=cam)
    img = scenes.render(plant, cam, pose)
    end_only = Associator(plant, cam, 1, AssociationParams(direction=1, init="end"))
    assert end_only.update(0, 0.0, dets, img, None).status == "initialised"  # the same frame starts "end"
    seed_only = Associator(plant, cam, 1, AssociationParams(direction=1, init="none"))
    a = seed_only.update(0, 0.0, dets, img, None)
    assert a.status == "uninitialised" and not seed_only.initialised
    assert seed_association_from_pose(seed_only, a, _shifted(pose, 0.2 * plant.row_axis(1))) >= 4
    ok, bad = _score(plant, tf, seed_only.update(1, 1 / 3.0, dets, img, None))
    assert ok >= 4 and bad == 0, (ok, bad)


class _GivenDetections:
    """Detector stand-in for the pipeline test: returns the detections set for the next frame (the
    thing under test is the pipeline's gap handling, not a detector)."""

    name = "given"

    def __init__(self):
        self.next = None

    def detect(self, image):
        return self.next


def _fly_pipeline_with_gap(plant, cam, skip: range, gap_factor: float, confirm_at: int = 3,
                           inits_after_gap: list | None = None, n: int = 24, vel_bias_m_s: float = 0.0,
                           reacquire_s: float = 2.0, score_from: int = 14, out: dict | None = None,
                           vel_scale: float = 1.0, positions: bool = False, pos_drift_m_s: float = 0.0,
                           shift_at: int | None = None, id_jump_cols: float | None = None):
    """FramePipeline along row 1 from before its start at 0.28 m per frame and 3 fps, frames in `skip`
    not delivered (a stall); returns (correct, wrong) ids over the frames after the gap (from frame
    `score_from` on). `vel_bias_m_s` is added to the telemetry velocity along the row during the
    stall (the dead-reckoned pose is then that much x the stall off); `out` gets the pipeline's
    counters. `vel_scale` multiplies every reported velocity (a simulator starved of CPU); with
    `positions` the telemetry carries the positions as well, wandering off the true ones along the
    row at `pos_drift_m_s` (a GNSS error that drifts). `shift_at`: before that frame every tracked
    id is moved one column on (what the LK tracks did in a gust); `id_jump_cols` overrides the
    pipeline's id-jump bound."""
    from inspector.estimation.localizer import LocalizerParams, TelemetrySample
    from inspector.mission.inspection import FramePipeline, TelemetryHistory
    from inspector.mission.planner import RowPlan

    dt_s, step_m = 1.0 / 3.0, 0.28
    poses = scenes.flight_poses(plant, 1, -6.0, step_m, n, standoff_m=16)
    axis = plant.row_axis(1)
    hist = TelemetryHistory()
    v_enu = axis * step_m / dt_s
    stall_s = (100.0 + (skip.start - 1) * dt_s, 100.0 + skip.stop * dt_s) if len(skip) else (0.0, 0.0)
    for i in range(int(n * dt_s * 50) + 10):  # true velocity at 50 Hz (NED) for the dead reckoning
        t = 100.0 + 0.02 * i
        v = (v_enu + (axis * vel_bias_m_s if stall_s[0] < t < stall_s[1] else 0.0)) * vel_scale
        lon = lat = h = float("nan")
        if positions:
            lon, lat, h = plant.frame.to_geodetic(poses[0].position_m + (v_enu + axis * pos_drift_m_s) * (t - 100.0))
        hist.add(TelemetrySample(t, float(lat), float(lon), float(h), vn_m_s=float(v[1]), ve_m_s=float(v[0]),
                                 vd_m_s=float(-v[2])))
    det = _GivenDetections()
    pipe = FramePipeline(plant, cam, det, LocalizerParams())
    pipe.tel_history = hist
    pipe.reanchor_gap_factor = gap_factor
    pipe.reacquire_s = reacquire_s
    if id_jump_cols is not None:
        pipe.id_jump_cols = id_jump_cols
    rp = RowPlan.__new__(RowPlan)
    object.__setattr__(rp, "row", 1)
    object.__setattr__(rp, "direction", 1)
    pipe.start_row(rp, init="end")
    rng = np.random.default_rng(3)
    ok = bad = 0
    notes: list[str] = []
    from inspector.frames import Frame
    from inspector.types import Detections

    for k, pose in enumerate(poses):
        if k in skip:
            continue
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        img = scenes.render(plant, cam, pose, seed=k)
        det.next = Detections(tuple(scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=0.03, n_false=1,
                                                                 cam=cam)), {}, "given")
        # the frame's own sample without the position: the filter runs on vision alone as in the
        # velocity-only cases (the history keeps the positions for the dead reckoning)
        tel = dataclasses.replace(hist.at(100.0 + k * dt_s), lat_deg=np.nan, lon_deg=np.nan, alt_m=np.nan)
        if k == shift_at:
            pipe.associator.shift_ids(1)
        res = pipe.process(Frame(k, 100.0 + k * dt_s, img), tel, save_patches=False)
        notes.append(res.note)
        if k == confirm_at:
            pipe.confirm_anchor()  # what the controller does once the bench end was seen in 3 frames
        a = pipe.last_association
        if k > max(skip.stop, score_from) and a is not None:
            o, b = _score(plant, tf, a)
            ok, bad = ok + o, bad + b
        if k == skip.stop and inits_after_gap is not None:
            inits_after_gap.append(pipe.associator.p.init)
    if out is not None:
        out.update(n_id_jumps=pipe.n_id_jumps, n_reanchors=pipe.n_reanchors, n_reacquires=pipe.n_reacquires,
                   n_rejected=pipe.n_reacquire_rejected, notes=[n for n in notes if n])
    return ok, bad, pipe.n_reanchors


def test_pipeline_reanchors_after_a_gap_of_three_frame_intervals(world):
    """A 1.0 s stall at 3 fps (0.84 m flown: most of a column) is a long gap for the pipeline though
    not above its absolute 1 s bound: the tracks are dropped and the ids re-seeded from the
    dead-reckoned pose, and the ids after the gap are right. (In a fault flight the LK tracks carried
    every id one column on over such a gap; this synthetic scene does not reproduce that, so the
    test pins the rule: the regular frames never re-anchor, the gap does.)"""
    plant, cam = world
    ok, bad, n_re = _fly_pipeline_with_gap(plant, cam, range(12, 14), gap_factor=1.8)
    assert n_re == 1
    assert ok >= 100 and bad == 0, (ok, bad)
    _, _, n_re_absolute_bound = _fly_pipeline_with_gap(plant, cam, range(12, 14), gap_factor=100.0)
    assert n_re_absolute_bound == 0  # the old rule: 1.0 s is not above 1 s
    ok, bad, n_re = _fly_pipeline_with_gap(plant, cam, range(0), gap_factor=1.8)
    assert n_re == 0 and bad == 0 and ok >= 100, (ok, bad, n_re)


def test_gap_dead_reckoning_follows_the_positions_when_the_velocity_overstates_the_motion(world):
    """PX4 SITL starved of CPU reported velocities 25-75 % above what its positions (and the camera)
    moved: after a 1 s gap the velocity-only dead reckoning seeds the ids most of a column ahead.
    With the positions in the telemetry the gap is bridged with them and the ids stay right."""
    plant, cam = world
    ok, bad, n_re = _fly_pipeline_with_gap(plant, cam, range(12, 14), gap_factor=1.8, vel_scale=1.9,
                                           positions=True)
    assert n_re == 1
    assert ok >= 100 and bad == 0, (ok, bad)
    ok_v, bad_v, n_re_v = _fly_pipeline_with_gap(plant, cam, range(12, 14), gap_factor=1.8, vel_scale=1.9)
    assert n_re_v == 0 or bad_v > ok_v, (ok_v, bad_v, n_re_v)  # velocity only: refused or wrong


def test_gap_dead_reckoning_keeps_the_velocity_when_the_gnss_wanders(world):
    """Exact velocities, positions drifting along the row at 0.5 m/s (a GNSS error absorbing a jump):
    the vision poses before the gap show the velocity to be the better one, and the ids after the
    gap are right."""
    plant, cam = world
    ok, bad, n_re = _fly_pipeline_with_gap(plant, cam, range(12, 14), gap_factor=1.8, positions=True,
                                           pos_drift_m_s=0.5)
    assert n_re == 1
    assert ok >= 100 and bad == 0, (ok, bad)


def test_dead_reckoning_source_follows_the_vision_motion():
    from inspector.mission.inspection import dead_reckoning_source

    rng = np.random.default_rng(4)
    vision = np.array([[1.6, 0.05, 0.0]] * 6) + rng.normal(0.0, 0.08, (6, 3))  # 2 s at 0.8 m/s, PnP noise
    truth = np.array([[1.6, 0.05, 0.0]] * 6)
    assert dead_reckoning_source(vision, truth * 1.5, truth + rng.normal(0, 0.01, (6, 3))) == "gnss"
    assert dead_reckoning_source(vision, truth, truth + [0.6, 0.2, 0.0]) == "velocity"  # GNSS wanders
    assert dead_reckoning_source(vision, truth, truth) == "velocity"  # both good: the velocity
    assert dead_reckoning_source(vision[:2], truth[:2] * 1.5, truth[:2]) == "velocity"  # too few pairs
    with pytest.raises(ValueError, match="pairs differ"):
        dead_reckoning_source(vision, truth[:3], truth)


def test_dead_reckoning_displacement_takes_positions_unless_they_jump():
    from inspector.mission.inspection import dead_reckoning_displacement

    d_pos = np.array([0.6, 0.05, 0.0])
    d, src = dead_reckoning_displacement(d_pos, 1.7 * d_pos)  # velocity scale error: positions
    assert src == "gnss" and np.allclose(d, d_pos)
    d, src = dead_reckoning_displacement(d_pos + [3.0, 1.0, 0.0], d_pos)  # a GNSS jump in the gap
    assert src == "velocity" and np.allclose(d, d_pos)
    d, src = dead_reckoning_displacement(None, d_pos)
    assert src == "velocity" and np.allclose(d, d_pos)
    d, src = dead_reckoning_displacement(np.full(3, np.nan), d_pos)
    assert src == "velocity"


def test_gnss_displacement_interpolates_and_continues_past_the_newest_sample():
    from inspector.estimation.localizer import TelemetrySample
    from inspector.geo import LocalFrame
    from inspector.mission.inspection import TelemetryHistory

    frame = LocalFrame(16.6068, 49.1951, 250.0)
    h = TelemetryHistory()
    v = np.array([0.5, -0.3, 0.0])  # ENU [m/s]
    for i in range(101):  # 2 s at 50 Hz
        t = 10.0 + 0.02 * i
        lon, lat, alt = frame.to_geodetic(v * (t - 10.0))
        h.add(TelemetrySample(t, float(lat), float(lon), float(alt), float(v[1]), float(v[0]), 0.0))
    d = h.gnss_displacement_enu_m(10.31, 11.77, frame.to_enu)
    np.testing.assert_allclose(d, v * 1.46, atol=0.005)
    d = h.gnss_displacement_enu_m(11.5, 12.5, frame.to_enu)  # 0.5 s past the newest sample
    np.testing.assert_allclose(d, v * 1.0, atol=0.005)
    assert h.gnss_displacement_enu_m(5.0, 11.0, frame.to_enu) is None


def test_pipeline_gap_before_the_anchor_is_confirmed_restarts_from_the_bench_end(world):
    """A frame gap while the anchor is still being confirmed (the bench end in view) gives a fresh
    associator that initialises at the bench end as the row did, not a seed-only one that would wait
    for a dead-reckoned seed (and hold the confirmation until the bounded search)."""
    plant, cam = world
    inits: list = []
    ok, bad, n_re = _fly_pipeline_with_gap(plant, cam, range(2, 5), gap_factor=1.8, confirm_at=8,
                                           inits_after_gap=inits)
    assert inits == ["end"]
    assert n_re == 0  # no dead-reckoned seed before the confirmation
    assert ok >= 100 and bad == 0, (ok, bad)
    inits = []
    _fly_pipeline_with_gap(plant, cam, range(12, 14), gap_factor=1.8, confirm_at=3, inits_after_gap=inits)
    assert inits == ["none"]  # after it: seed-only


def test_pipeline_reacquires_at_the_bench_end_when_the_dead_reckoning_is_ambiguous(world):
    """After a stall the dead-reckoned pose is half a column off (a velocity error during the stall),
    so no seed is ambiguous-free and none is taken. Seed-only, the row would have no ids from then on
    (a PPA2 flight under CPU load went 5 minutes without); after `reacquire_s` without ids the fresh
    associator may initialise at the bench end still in view, and the ids come back right."""
    plant, cam = world
    col_m = float(np.median([plant.modules[i].width_m for i in plant.row_modules(1)]))
    skip = range(12, 15)
    bias = 0.5 * col_m / ((len(skip) + 1) / 3.0)  # the dead-reckoned pose ends up 0.5 column off
    c: dict = {}
    ok, bad, n_re = _fly_pipeline_with_gap(plant, cam, skip, 1.8, n=34, vel_bias_m_s=bias,
                                           reacquire_s=float("inf"), score_from=15, out=c)
    assert n_re == 0 and c["n_reacquires"] == 0 and ok == 0 and bad == 0, (ok, bad, c)  # seed refused
    ok, bad, n_re = _fly_pipeline_with_gap(plant, cam, skip, 1.8, n=34, vel_bias_m_s=bias, reacquire_s=2.0,
                                           score_from=15, out=c)
    assert c["n_reacquires"] == 1 and n_re == 0, c
    assert ok >= 60 and bad == 0, (ok, bad)
    assert any("ids again after" in n and "(from a bench gap or end)" in n for n in c["notes"]), c["notes"]


def test_a_reacquisition_far_from_the_predicted_pose_is_ignored(world):
    """The same stall with the dead-reckoned pose 3.5 columns off: no seed (ambiguous), and the
    bench-end initialisation, though right here, disagrees with the prediction by more than
    `reacquire_max_cols`, so it is ignored every time (the check cannot tell which is wrong; a false
    gap on PPA2 initialised ids 2-17 columns off): no wrong id, no id at all."""
    plant, cam = world
    col_m = float(np.median([plant.modules[i].width_m for i in plant.row_modules(1)]))
    skip = range(12, 15)
    c: dict = {}
    ok, bad, n_re = _fly_pipeline_with_gap(plant, cam, skip, 1.8, n=34,
                                           vel_bias_m_s=3.5 * col_m / ((len(skip) + 1) / 3.0), score_from=15, out=c)
    assert c["n_reacquires"] >= 1 and c["n_rejected"] >= 1, c
    assert any("re-acquisition at a gap/end ignored" in n for n in c["notes"]), c["notes"]
    assert ok == 0 and bad == 0, (ok, bad)


def test_pose_column_offset_measures_ids_against_a_pose(world):
    """pose_column_offset of a correctly associated frame: 0 for the true pose, 0 or 1 half a column
    off, 3 for a pose 3 columns off along the row (the ids then read 3 columns behind it)."""
    from inspector.mission.inspection import pose_column_offset

    plant, cam = world
    col_m = float(np.median([plant.modules[i].width_m for i in plant.row_modules(1)]))
    poses = scenes.flight_poses(plant, 1, -6.0, 0.28, 6, standoff_m=16)
    assoc = Associator(plant, cam, 1, AssociationParams(direction=1, init="end"))
    rng = np.random.default_rng(2)
    a = None
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        dets = scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=0.03, n_false=1, cam=cam)
        a = assoc.update(k, k / 3.0, dets, scenes.render(plant, cam, pose, seed=k), None)
    assert assoc.initialised and _score(plant, tf, a)[1] == 0
    axis = plant.row_axis(1)
    assert pose_column_offset(assoc, a, pose) == 0.0
    assert pose_column_offset(assoc, a, _shifted(pose, 0.5 * col_m * axis)) in (-1.0, -0.5, 0.0, 0.5, 1.0)
    assert abs(pose_column_offset(assoc, a, _shifted(pose, 3.0 * col_m * axis))) == 3.0


def test_offset_gate_allows_for_a_gnss_jump_but_is_not_broken_by_a_spurious_one():
    from inspector.mission.inspection import offset_plausible

    bound = 6.0
    assert offset_plausible([1.0, 2.0, -1.0], [0, 0, 0], bound)
    assert not offset_plausible([6.0, 2.0, 0.0], [0, 0, 0], bound)  # 6.3 m: wrong row / association
    # a real 5 m jump moved the measured offset by -5 m: allowed for
    assert offset_plausible([-4.0, 2.0, -1.0], [5.0, 0.0, 0.0], bound)
    # a spurious 5 m "jump" (latency of the streams under a hard acceleration) must not reject a
    # consistent 2.2 m offset
    assert offset_plausible([-0.8, 1.9, -0.9], [-4.0, 2.5, 0.0], bound)
    assert not offset_plausible([7.0, 0.0, 0.0], [3.0, 0.0, 0.0], bound)  # neither within the bound


def test_dead_reckoned_attitude_follows_the_gimbal_from_the_vision_attitude(world):
    """The seed's attitude: the vision attitude of the reference frame turned by the telemetry camera
    rotation since (a gimbal pitch sweep of 26 deg and a 5 deg yaw), keeping its mounting offset from the
    telemetry attitude; without a camera attitude in the telemetry, the reference attitude itself."""
    from inspector.camera import camera_rotation_from_gimbal
    from inspector.estimation.localizer import LocalizerParams, TelemetrySample
    from inspector.mission.inspection import FramePipeline, TelemetryHistory
    from inspector.mission.planner import RowPlan

    plant, cam = world
    pipe = FramePipeline(plant, cam, _GivenDetections(), LocalizerParams())
    rp = RowPlan.__new__(RowPlan)
    object.__setattr__(rp, "row", 1)
    object.__setattr__(rp, "direction", 1)
    pipe.start_row(rp)
    hist = TelemetryHistory()
    for i in range(101):  # 2 s: pitch -57 -> -31 deg, yaw 90 -> 95 deg
        f = i / 100.0
        hist.add(TelemetrySample(10.0 + 0.02 * i, gimbal_yaw_deg=90.0 + 5.0 * f, gimbal_pitch_deg=-57.0 + 26.0 * f,
                                 gimbal_roll_deg=0.0))
    pipe.tel_history = hist
    c, s_ = np.cos(np.radians(1.5)), np.sin(np.radians(1.5))
    mount = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])  # 1.5 deg about the optical axis
    r0 = camera_rotation_from_gimbal(90.0, -57.0, 0.0) @ mount
    r1 = pipe.rotated_since(10.0, 12.0, r0)
    np.testing.assert_allclose(r1, camera_rotation_from_gimbal(95.0, -31.0, 0.0) @ mount, atol=1e-9)
    pipe.tel_history = TelemetryHistory()
    pipe.tel_history.add(TelemetrySample(10.0))
    pipe.tel_history.add(TelemetrySample(12.0))
    np.testing.assert_allclose(pipe.rotated_since(10.0, 12.0, r0), r0)


def test_ids_carried_one_column_on_are_caught_against_the_dead_reckoning(world):
    """Every tracked id moved one column on mid-row (an 8 m/s gust under CPU load did this for three
    frames in a fault flight, every PnP pose accepted, the filtered pose 3 m along the row): the
    accepted PnP pose is a column from the dead-reckoned one, the ids are replaced and the filter
    restarted; without the check the ids stay a column off."""
    plant, cam = world
    out: dict = {}
    ok, bad, _ = _fly_pipeline_with_gap(plant, cam, range(0), gap_factor=1.8, shift_at=12, score_from=12, out=out)
    assert out["n_id_jumps"] == 1, out["notes"]
    assert any("ids replaced" in n for n in out["notes"]), out["notes"]
    assert ok >= 100 and bad == 0, (ok, bad)  # from the frame after the shift
    out_off: dict = {}
    ok_off, bad_off, _ = _fly_pipeline_with_gap(plant, cam, range(0), gap_factor=1.8, shift_at=12, score_from=12,
                                                id_jump_cols=float("inf"), out=out_off)
    assert out_off["n_id_jumps"] == 0
    assert bad_off > 3 * bad + 20, (ok_off, bad_off, bad)


def test_regular_frames_and_gaps_raise_no_id_jump(world):
    """The check stays quiet on a clean row, over a re-anchored gap and with the velocity 1.9x the
    motion when the positions carry the dead reckoning."""
    plant, cam = world
    for kw in ({}, {"skip": range(12, 14)}, {"skip": range(12, 14), "vel_scale": 1.9, "positions": True}):
        out: dict = {}
        ok, bad, _ = _fly_pipeline_with_gap(plant, cam, kw.pop("skip", range(0)), gap_factor=1.8, out=out, **kw)
        assert out["n_id_jumps"] == 0, (kw, out["notes"])
        assert bad == 0 and ok >= 100, (kw, ok, bad)

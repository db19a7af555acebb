"""Association with the plant model on synthetic flights with neighbouring rows in view."""

import dataclasses

import numpy as np
import pytest

from tests import scenes
from inspector.vision.association import Associator, AssociationParams, RowChain, pitch_steps, pnp_residual_px


@pytest.fixture(scope="module")
def world():
    return scenes.make_plant(), scenes.small_camera()


def fly(plant, cam, start_m, n, direction=1, drop_p=0.04, n_false=2, shift_at=None, use_pose=False,
        init="any", seed=3, step_m=0.33, hide_line=None, shift=None):
    """Run the associator along row 1; score every associated detection against truth.

    shift_at, shift : at that frame, `shift(assoc)` corrupts the ids (default: all one column on)

    hide_line : (line, frames) - that line of row 1 is not detected in those frames (out of view:
        a fixed camera pitched up by an overshoot) [-]"""
    poses = scenes.flight_poses(plant, 1, start_m, step_m, n, standoff_m=16, wobble_deg=0.5, direction=direction)
    assoc = Associator(plant, cam, 1, AssociationParams(direction=direction, init=init))
    rng = np.random.default_rng(seed)
    out = {"ok": 0, "bad": 0, "neighbour": 0, "bad_frames": [], "status": [], "frames": []}
    for k, pose in enumerate(poses):
        if shift_at is not None and k == shift_at:
            (shift or (lambda a: a.shift_ids(1)))(assoc)
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        img = scenes.render(plant, cam, pose, seed=k)
        if hide_line is not None and k in hide_line[1]:
            keep = np.array([not (plant.modules[i].row == 1 and int(plant.ids[i].split("-")[2]) == hide_line[0])
                             for i in tf.visible_idx], bool)
            tf = dataclasses.replace(tf, visible_idx=tf.visible_idx[keep], visible_px=tf.visible_px[keep],
                                     partial_idx=tf.partial_idx[:0], partial_px=[])
        dets = scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=drop_p, n_false=n_false, cam=cam)
        a = assoc.update(k, k / 3.0, dets, img, pose if use_pose else None)
        centres = tf.visible_px.mean(axis=1)
        bad_here = 0
        for ad in a.detections:
            if ad.module_id is None:
                continue
            c = np.asarray(ad.detection.center_px)
            j = int(np.argmin(np.linalg.norm(centres - c, axis=1)))
            true_id = plant.ids[tf.visible_idx[j]]
            if true_id == ad.module_id:
                out["ok"] += 1
            else:
                out["bad"] += 1
                bad_here += 1
                out["neighbour"] += plant.module(true_id).row != 1
        if bad_here:
            out["bad_frames"].append(k)
        out["status"].append(a.status)
        out["frames"].append((tf, a))
    out["repairs"] = assoc.n_repairs
    return out


def _ids_by_line(a) -> dict[int, int]:
    """Associated detections per row line in one frame's Association."""
    n: dict[int, int] = {}
    for ad in a.detections:
        if ad.module_id is not None:
            n[ad.line] = n.get(ad.line, 0) + 1
    return n


def _correct(r):
    return r["ok"] / max(1, r["ok"] + r["bad"])


def test_flight_from_the_row_start_with_noise_drops_false_positives(world):
    plant, cam = world
    r = fly(plant, cam, -8.0, 45)
    assert r["ok"] > 700
    assert _correct(r) >= 0.999
    assert r["neighbour"] == 0
    # initialised from the bench end; the output carries centres and world points
    first = next(i for i, s in enumerate(r["status"]) if s != "uninitialised")
    tf, a = r["frames"][first]
    assert a.kind == "center" and a.image_px.shape == (len(a.module_ids), 2) and a.world_m.shape == (len(a.module_ids), 3)
    assert any(a.anchors.bench_end for _, a in r["frames"][first:first + 4])


def test_backward_flight_from_the_row_end(world):
    plant, cam = world
    r = fly(plant, cam, 40.0, 30, direction=-1)
    assert r["ok"] > 300
    assert _correct(r) >= 0.999
    assert r["neighbour"] == 0


def test_mid_row_start_initialises_at_a_gap(world):
    plant, cam = world
    r = fly(plant, cam, 14.0, 30, use_pose=True, init="gap")
    assert r["status"][0] in ("initialised", "uninitialised")
    assert "uninitialised" not in r["status"][3:]
    assert r["ok"] > 500
    assert _correct(r) >= 0.999
    assert r["neighbour"] == 0
    # labelled gaps agree with truth
    n_true = n_found = 0
    for tf, a in r["frames"]:
        for g in tf.gaps:
            n_true += 1
            n_found += any(gp.bench_a == g[1] and np.hypot(gp.u_px - g[3], gp.v_px - g[4]) < 8 for gp in a.anchors.gaps)
    assert n_found / n_true >= 0.9


def test_injected_off_by_one_is_detected_and_repaired(world):
    plant, cam = world
    r = fly(plant, cam, 3.0, 50, shift_at=10)
    assert r["repairs"] >= 1
    # a bench gap is always in view here: the shift is caught in the very frame it is injected
    assert r["status"][10] == "repaired"
    assert all(k < 10 or k > 12 for k in r["bad_frames"]) or not r["bad_frames"]
    assert _correct(r) >= 0.999


def test_row_chain_and_pnp_residual(world):
    plant, cam = world
    ch = RowChain(plant, 1)
    assert len(ch) == 30 and ch.boundaries == {9, 19}
    assert ch.step_ratio(9, 1, 1) == pytest.approx((0.992 + 0.6) / 0.992, rel=1e-3)
    pose = scenes.flight_poses(plant, 1, 10.0, 0.33, 1, standoff_m=16)[0]
    from inspector.camera import project_points
    idx = plant.row_modules(1)
    px, _ = project_points(cam, pose, plant.centers_m[idx])
    assert pnp_residual_px(cam, px, plant.centers_m[idx]) < 1e-3


def test_bad_params_rejected(world):
    plant, cam = world
    with pytest.raises(ValueError, match="direction"):
        Associator(plant, cam, 1, AssociationParams(direction=0))



def _associate_with_shifted_prediction(plant, cam, poses, init: str, shift_m: float):
    """Row 1 associated from exact detections of `poses` while the predicted pose is `shift_m` [m]
    off along the row: yields (truth frame, association) per frame."""
    from inspector.types import Pose

    assoc = Associator(plant, cam, 1, AssociationParams(init=init))
    rng = np.random.default_rng(0)
    axis = plant.row_axis(1)
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        dets = scenes.detections_from_truth(tf, rng, noise_px=0.5, drop_p=0.0, n_false=0, cam=cam)
        pred = Pose(pose.r_world_from_cam, pose.position_m + shift_m * axis)
        yield tf, assoc.update(k, k / 3.0, dets, scenes.render(plant, cam, pose, seed=k), pred)


def test_bench_end_init_needs_the_predicted_pose_to_agree(world):
    # a weak detector's first detection of a line looks like a row end; the model end column
    # projected with the predicted pose must be within init_max_offset_m of the detected end
    plant, cam = world
    poses = scenes.flight_poses(plant, 1, -8.0, 0.33, 6, standoff_m=16, wobble_deg=0.0)
    for shift_m, expect_init in ((0.0, True), (2.0, True), (10.0, False)):
        inited = False
        for _, a in _associate_with_shifted_prediction(plant, cam, poses, "end", shift_m):
            inited |= a.status != "uninitialised"
        assert inited == expect_init, shift_m

# ---------------------------------------------------------------------------------------------
# rendered replicas (sitl renderer) through `replay_flight` with the truth pseudo-detector;
# figures computed by tests/replica_acceptance.py (issue 5's acceptance numbers)

@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    """Short replicas, rendered once per module: PPB's oblique approach to the bench end
    (20 frames) and PPA2's first 45 frames (a neighbouring row's bench gap from frame 33)."""
    from sitl.dataset import make_flight

    root = tmp_path_factory.mktemp("replicas")
    return {"ppb": make_flight("ppb", root / "ppb", frames=20, progress=False),
            "ppa2": make_flight("ppa2", root / "ppa2", frames=45, progress=False)}


def _replay(flight, out, **kw):
    from inspector.replay import ReplayOptions, replay_flight
    from tests.replica_acceptance import acceptance

    replay_flight(flight, out, ReplayOptions(detector="truth", **kw))
    return acceptance(out, flight)


@pytest.mark.slow
def test_ppb_replica_association_starts_at_the_oblique_bench_end(replicas, tmp_path):
    # PPB starts looking obliquely at the row end: the lines converge (perspective) and the end
    # column is slanted; before the vanishing-point parallelism check and the slanted column
    # check the association only started ~22 frames in
    for name, kw in (("clean", {}), ("noisy", dict(truth_noise_px=1.0, truth_drop_rate=0.05, truth_fp_per_frame=0.5,
                                                    truth_seed=3))):
        r = _replay(replicas["ppb"], tmp_path / name, **kw)
        assert r["assoc_first_frame"] is not None and r["assoc_first_frame"] <= 3, (name, r)
        assert r["end_latency"] and r["end_latency"][0] is not None and r["end_latency"][0] <= 3, (name, r)
        assert r["id_checked"] > 300, (name, r)
        assert r["id_accuracy"] >= 0.999, (name, r["wrong_examples"])
        assert r["neighbour_frames"] == 0, (name, r)


@pytest.mark.slow
def test_ppa2_replica_gaps_of_the_neighbouring_row_and_ids(replicas, tmp_path):
    # truth/gaps.csv lists every fully visible gap of every row; in these frames it is row 2's
    # (the inspected row is 1), found visually and labelled through this frame's PnP pose
    r = _replay(replicas["ppa2"], tmp_path / "clean")
    assert r["gap_possible_other"] >= 10, r
    # at most the first listed frame is missed: there the module beyond the gap is within the
    # structure's 1 px border margin (so not "seen across"); the 120-frame replica gives 150/151
    assert r["gap_possible_other"] - r["gap_found_other"] <= 1, r
    assert r["gap_false"] <= 2, r
    assert r["end_latency"] and r["end_latency"][0] is not None and r["end_latency"][0] <= 3, r
    assert r["id_checked"] > 1000 and r["id_accuracy"] >= 0.999, r["wrong_examples"]
    assert r["neighbour_frames"] == 0, r
    # degraded detector: 1 px corner noise, 5 % drops, 0.5 false boxes per frame
    r = _replay(replicas["ppa2"], tmp_path / "noisy", truth_noise_px=1.0, truth_drop_rate=0.05,
                truth_fp_per_frame=0.5, truth_seed=3)
    assert r["gap_possible_other"] - r["gap_found_other"] <= 2, r
    assert r["id_accuracy"] >= 0.999 and r["neighbour_frames"] == 0, r


@pytest.mark.parametrize("drop_side", ["a", "b"])
@pytest.mark.parametrize("line", [0, 1])
def test_gap_start_with_the_module_next_to_the_gap_missed_on_one_line(world, drop_side, line):
    """A missed module beside the gap makes that line's pair "wide": one of its modules is a column
    further from the gap than the pair says. Seeding from it gave the whole line one column off
    (18 of 37 ids wrong); the narrow line's seeds carry over to it instead."""
    plant, cam = world
    for start_m in (9.0, 10.5, 20.0):
        pose = scenes.flight_poses(plant, 1, start_m, 0.33, 1, standoff_m=16)[0]
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        dets = scenes.detections_from_truth(tf, np.random.default_rng(0), noise_px=1.0, drop_p=0.0, n_false=0,
                                            cam=cam)
        drop = set()
        for g in plant.bench_gaps(1):
            bench = plant.bench(1, g.bench_a if drop_side == "a" else g.bench_b)
            drop.add(plant.ids[bench.grid[line, bench.grid.shape[1] - 1 if drop_side == "a" else 0]])
        centres = tf.visible_px.mean(axis=1)

        def true_id(d):
            return plant.ids[tf.visible_idx[int(np.argmin(np.linalg.norm(centres - np.asarray(d.center_px), axis=1)))]]

        keep = [d for d in dets if true_id(d) not in drop]
        assoc = Associator(plant, cam, 1, AssociationParams(direction=1, init="gap"))
        a = assoc.update(0, 0.0, keep, scenes.render(plant, cam, pose), pose)
        assert a.status == "initialised"
        labelled = [(ad.module_id, true_id(ad.detection)) for ad in a.detections if ad.module_id is not None]
        n_row = sum(1 for d in keep if plant.module(true_id(d)).row == 1)
        assert len(labelled) >= 0.9 * n_row, (start_m, len(labelled), n_row)
        assert all(m == t for m, t in labelled), (start_m, [p for p in labelled if p[0] != p[1]][:4])


@pytest.mark.parametrize("line", [0, 1])
def test_a_line_that_left_the_view_gets_its_ids_back(world, line):
    """A PX4 flight under load overshot the anchor view point and its fixed camera lost the top line
    of the row for a few frames; the tracks of that line died and the associator went on with one
    line for the whole row (10 of 20 modules without a patch). A line seen again is seeded from the
    tracked line one module height across, and its ids are right."""
    plant, cam = world
    hidden = range(6, 14)  # longer than the tracks survive unseen
    r = fly(plant, cam, -8.0, 30, hide_line=(line, hidden))
    assert _correct(r) >= 0.999, r["bad_frames"]
    for k in range(hidden.stop + 1, 30):
        n = _ids_by_line(r["frames"][k][1])
        assert n.get(line, 0) >= 4, (k, n)  # the hidden line has its ids again a frame after it is back


@pytest.mark.parametrize("hidden", [0, 1])
def test_gap_point_at_bench_mid_height_when_one_line_is_out_of_view(world, hidden):
    """A gap seen on one line of a two-line row (the other line out of view or not detected) was
    put at that line's mid-height, half a module height from the bench's mid-height point
    (DESIGN.md; issue 10, ppa1-thermal). The line is identified, so the point moves there."""
    plant, cam = world
    frames = range(14, 30)
    r = fly(plant, cam, 6.0, 30, drop_p=0.0, n_false=0, hide_line=(hidden, frames))
    errs = []
    for k in frames:
        tf, a = r["frames"][k]
        truth = [(u, v) for row, _, _, u, v in tf.gaps if row == 1]
        pts = [(g.u_px, g.v_px) for g in a.anchors.gaps if g.row == 1]
        if truth and pts:
            errs.append(float(np.min(np.linalg.norm(np.array(pts) - np.array(truth[0]), axis=1))))
    assert len(errs) >= 5
    assert max(errs) < 8.0



def _shallow_poses(plant, start_m: float, n: int, back_m: float = 20.0, up_m: float = 11.0, step_m: float = 0.33):
    """Camera poses along row 1 seen at a shallow angle (~29 deg down, as the thermal replicas'
    oblique view): the row behind lies close above it in the image."""
    from inspector.camera import look_at

    a, b = scenes.row_chain_m(plant, 1)
    axis = (b - a) / np.linalg.norm(b - a)
    n_h = plant.row_normal(1) * np.array([1.0, 1.0, 0.0])
    n_h /= np.linalg.norm(n_h)
    out = []
    for i in range(n):
        target = a + axis * (start_m + i * step_m)
        out.append(look_at(target + back_m * n_h + np.array([0.0, 0.0, up_m]), target))
    return out


@pytest.mark.parametrize("dz_m", [0.0, -2.5])
def test_height_error_of_the_model_does_not_lock_onto_the_neighbouring_row(dz_m):
    # ppa2-thermal seed 9090: the model sits 0.8 m high and GNSS adds ~1 m, so the predicted pose
    # is ~2 m low; at a shallow view that moves the projected inspected row by more than half the
    # image pitch of the rows, onto the row behind (the old nearest-row rule then initialised on
    # that row's end and gave every module of it the inspected row's ids). The PnP pose of the
    # group (range from the modules' size) tells the rows apart: only row 1's ids are given out.
    # dz = 0: the row behind enters the view before row 1 and is for a while the only full group
    # (the old rule gave 641 neighbour ids in either case).
    from inspector.camera import CameraModel, project_points
    from inspector.types import Pose

    plant = scenes.make_plant(row_pitch_m=9.0)
    cam = CameraModel(640, 512, 1107.8, 1107.8, 319.5, 255.5, (-0.03, 0.0, 0.0, 0.0, 0.0))  # thermal replicas'
    poses = _shallow_poses(plant, -6.0, 40)
    pred = [Pose(p.r_world_from_cam, p.position_m + np.array([0.0, 0.0, dz_m])) for p in poses]
    # the test is meaningful: with dz = -2.5 m the predicted projection of row 1 is nearer row 2's
    # true image position than row 1's own
    mid = [plant.row_modules(r)[len(plant.row_modules(r)) // 2] for r in (1, 2)]
    true_uv, _ = project_points(cam, poses[20], plant.centers_m[mid])
    pred_uv, _ = project_points(cam, pred[20], plant.centers_m[mid[0]][None])
    d_own, d_next = abs(pred_uv[0, 1] - true_uv[0, 1]), abs(pred_uv[0, 1] - true_uv[1, 1])
    assert (d_next < d_own) == (dz_m != 0.0)
    assoc = Associator(plant, cam, 1, AssociationParams(direction=1))
    rng = np.random.default_rng(5)
    ok = bad = neighbour = 0
    first = None
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        dets = scenes.detections_from_truth(tf, rng, noise_px=0.8, drop_p=0.02, n_false=1, cam=cam)
        a = assoc.update(k, k / 3.0, dets, scenes.render(plant, cam, pose, seed=k), pred[k])
        centres = tf.visible_px.mean(axis=1)
        for ad in a.detections:
            if ad.module_id is None:
                continue
            j = int(np.argmin(np.linalg.norm(centres - np.asarray(ad.detection.center_px), axis=1)))
            true_id = plant.ids[tf.visible_idx[j]]
            ok += true_id == ad.module_id
            bad += true_id != ad.module_id
            neighbour += plant.module(true_id).row != 1
        if first is None and a.status != "uninitialised":
            first = k
    assert first is not None and first <= 15  # initialised at the row start, not waiting for a gap
    assert neighbour == 0
    assert ok > 300 and ok / (ok + bad) >= 0.995  # a false box may sit next to a module


def test_one_side_of_one_line_a_column_ahead_is_repaired_at_the_gap(world):
    # ppa2-thermal seeds 3131 / 4242: a false box on the ground of a bench gap, in view before the
    # gap is confirmed, took the next bench's first column in the top line; that line's modules
    # beyond it stayed one column ahead. With a wide gap (1.2 m: a model gap step of 2.2 pitches,
    # as in PPA2) the spacing model reads the span across the gap as gap + missed module, so
    # both sides keep their ids; the confirmed gap and the PnP residual move the far side back.
    plant = scenes.make_plant(bench_gap_m=1.2)
    _, cam = world
    ch = RowChain(plant, 1)
    assert ch.step_ratio(9, 1, 1) == pytest.approx((0.992 + 1.2) / 0.992, rel=1e-3)

    def far_side_of_top_line_ahead(assoc):
        assoc.track_k = {t: (l, k + 1 if (l == 0 and k >= 10) else k) for t, (l, k) in assoc.track_k.items()}

    clean = fly(plant, cam, 3.0, 40, n_false=0)  # the same flight uncorrupted (its own rare misses)
    r = fly(plant, cam, 3.0, 40, shift_at=10, shift=far_side_of_top_line_ahead, n_false=0)
    assert r["repairs"] >= 1
    assert "repaired" in r["status"][10:13]
    # wrong ids only in the frames the clean flight has them, and in the 3 frames after the injection
    assert set(r["bad_frames"]) <= set(clean["bad_frames"]) | {10, 11, 12}, (r["bad_frames"], clean["bad_frames"])
    assert r["neighbour"] == 0 and _correct(r) >= 0.995



def test_gap_init_needs_the_predicted_pose_to_agree(world):
    # ppa2-thermal seed 5151: a missed module inside a bench passed as a gap and was matched to the
    # nearest model gap, 10 m away (the next one farther still, so not "ambiguous"); ids stayed 11
    # columns off. Like a bench end, a gap initialises only within init_max_offset_m (6 m) along
    # the row of where the predicted pose projects it. One gap per row here (two 15-column
    # benches), so the ambiguity rule cannot refuse it.

    plant = scenes.make_plant(benches=(15, 15))
    _, cam = world
    poses = scenes.flight_poses(plant, 1, 13.0, 0.33, 8, standoff_m=16, wobble_deg=0.0)
    for shift_m, expect_init in ((0.0, True), (2.0, True), (-8.0, False), (8.0, False)):
        inited, bad = False, 0
        for tf, a in _associate_with_shifted_prediction(plant, cam, poses, "gap", shift_m):
            inited |= a.status != "uninitialised"
            centres = tf.visible_px.mean(axis=1)
            for ad in a.detections:
                if ad.module_id is not None:
                    j = int(np.argmin(np.linalg.norm(centres - np.asarray(ad.detection.center_px), axis=1)))
                    bad += plant.ids[tf.visible_idx[j]] != ad.module_id
        assert inited == expect_init, shift_m
        assert bad == 0, shift_m


def test_pitch_steps_count_a_long_hole_in_the_lines_own_pitch():
    # a line seen in perspective (t = 1000 x / (x + 30): the pitch shrinks from 33 to 22 px along
    # it) with boxes 7 % wider than the module pitch and 6 modules missed (x = 4..9): the paper's
    # ratio (distance / mean box width) counts the hole as 6.4 model steps, nearer 6 than 7;
    # the line's own fitted joint pitch counts 7
    def t_of(x):
        return 1000.0 * x / (x + 30.0)

    xs = np.array([0, 1, 2, 3, 10, 11, 12, 13, 14, 15], float)
    t = t_of(xs)
    pitch_px = 1000.0 * 30.0 / (xs + 30.0) ** 2  # dt/dx at each member
    w = 1.07 * pitch_px / 1.02  # box widths; the model's joint step is 1.02 widths
    ratios = np.diff(t) / (0.5 * (w[:-1] + w[1:]))
    kinds = ["joint" if abs(r - 1.0) < 0.2 else "wide" for r in ratios]
    assert kinds.count("wide") == 1
    hole = kinds.index("wide")
    assert abs(ratios[hole] / 1.02 - 6.0) < abs(ratios[hole] / 1.02 - 7.0)  # the paper's ratio: 6 columns
    steps = pitch_steps(t, ratios, kinds, 1.02)
    assert steps[hole] / 1.02 == pytest.approx(7.0, abs=0.15)
    assert np.array_equal(np.delete(steps, hole), np.delete(ratios, hole))  # joints keep their ratio
    # fewer than 3 joints: nothing to fit, the ratios stay
    assert np.array_equal(pitch_steps(t[2:6], ratios[2:5], kinds[2:5], 1.02), ratios[2:5])


def _widen(q: np.ndarray, f: float) -> np.ndarray:
    """A quad (4, 2) stretched by f along its own top/bottom edges, about its centre."""
    c = q.mean(axis=0)
    e = (q[1] - q[0]) + (q[2] - q[3])
    e = e / np.linalg.norm(e)
    r = q - c
    return c + r + np.outer((f - 1.0) * (r @ e), e)


def _fly_hidden(plant, cam, poses, hidden_ids, params, widen=1.0, seed=3):
    """Row 1 associated along `poses`; the modules `hidden_ids` are never detected (a detector's
    persistent misses: glare, a dark module) and every box is `widen` x as wide as its module.
    Yields (truth frame, association, correct ids, wrong ids) per frame; false boxes with an id
    are not counted (the eval scores them as false positives)."""
    hidden = {plant.index(m) for m in hidden_ids}
    assoc = Associator(plant, cam, 1, params)
    rng = np.random.default_rng(seed)
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        keep = np.array([i not in hidden for i in tf.visible_idx], bool)
        seen = dataclasses.replace(tf, visible_idx=tf.visible_idx[keep],
                                   visible_px=np.array([_widen(q, widen) for q in tf.visible_px[keep]]))
        dets, truth = scenes.detections_from_truth(seen, rng, noise_px=1.0, drop_p=0.02, n_false=1, cam=cam,
                                                   return_truth=True)
        true_of = {id(d): int(i) for d, i in zip(dets, truth)}
        a = assoc.update(k, k / 3.0, dets, scenes.render(plant, cam, pose, seed=k), None)
        ok = bad = 0
        for ad in a.detections:
            i = true_of[id(ad.detection)]
            if ad.module_id is not None and i >= 0:
                ok += plant.ids[i] == ad.module_id
                bad += plant.ids[i] != ad.module_id
        yield tf, a, ok, bad


@pytest.mark.parametrize("measure, max_wrong", [("pitch", 0), ("width", None)])
def test_long_hole_in_one_line_keeps_both_sides_ids(measure, max_wrong):
    # ppa2 (RGB) seed 2: the U-Net misses 5-7 modules of the bottom line under the sun reflection
    # and its boxes are ~5 % wider than the modules; counted in box widths the hole was a column
    # short and the better-seeded side re-labelled the other (bottom line one column off in 95 of
    # 150 frames, ids 87.3 %). Here the bottom line of row 1 misses 8 modules (bench 0, cols 4-11)
    # in every frame and the boxes are 7 % wider: with the line's own pitch no detected module gets
    # a wrong id; with the paper's box-width ratio (before) > 30 do.
    plant = scenes.make_plant(benches=(16, 16, 16))
    cam = scenes.small_camera()
    poses = scenes.flight_poses(plant, 1, -6.0, 0.33, 60, standoff_m=16, wobble_deg=0.5)
    res = list(_fly_hidden(plant, cam, poses, [f"1-0-1-{c}" for c in range(4, 12)],
                           AssociationParams(step_measure=measure), widen=1.07))
    ok, bad = sum(r[2] for r in res), sum(r[3] for r in res)
    assert ok > 1100
    if max_wrong is None:
        assert bad > 30  # the test can fail: the paper's ratio counts the hole a column short
    else:
        assert bad <= max_wrong


def test_gap_point_where_the_modules_next_to_the_gap_are_missed_on_one_line(world):
    # ppa2 (RGB) seed 2, frames 101-111: the bottom line's first 3-4 modules of bench 1 were missed,
    # its gap pair spanned the gap and the missed modules, and the anchor's mean over the two lines
    # put the gap point 28-44 px off (eval: 25 px), 13 of 79 gaps of the row lost. The ids say
    # which columns the pair spans; the point goes where the model puts the gap between them.
    # 1.2 m gaps (a gap step of 2.2 pitches, as PPA2's): the plain pair is "wide" too, so the
    # anchor cannot prefer it.
    plant = scenes.make_plant(bench_gap_m=1.2)
    _, cam = world
    poses = scenes.flight_poses(plant, 1, 6.0, 0.33, 30, standoff_m=16, wobble_deg=0.5)
    errs, bad = [], 0
    for tf, a, _, b in _fly_hidden(plant, cam, poses, [f"1-1-1-{c}" for c in range(3)], AssociationParams()):
        bad += b
        truth = [(u, v) for row, ba, _, u, v in tf.gaps if row == 1 and ba == 0]
        pts = [(g.u_px, g.v_px) for g in a.anchors.gaps if g.row == 1 and g.bench_a == 0]
        if truth and pts:
            errs.append(float(np.min(np.linalg.norm(np.array(pts) - np.array(truth[0]), axis=1))))
    assert bad == 0
    assert len(errs) >= 20
    assert max(errs) < 8.0, np.round(errs, 1)

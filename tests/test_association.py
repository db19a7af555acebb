"""Association with the plant model on synthetic flights with neighbouring rows in view."""

import dataclasses

import numpy as np
import pytest

from tests import scenes
from inspector.vision.association import Associator, AssociationParams, RowChain, pnp_residual_px


@pytest.fixture(scope="module")
def world():
    return scenes.make_plant(), scenes.small_camera()


def fly(plant, cam, start_m, n, direction=1, drop_p=0.04, n_false=2, shift_at=None, use_pose=False,
        init="any", seed=3, step_m=0.33, hide_line=None):
    """Run the associator along row 1; score every associated detection against truth.

    hide_line : (line, frames) - that line of row 1 is not detected in those frames (out of view:
        a fixed camera pitched up by an overshoot) [-]"""
    poses = scenes.flight_poses(plant, 1, start_m, step_m, n, standoff_m=16, wobble_deg=0.5, direction=direction)
    assoc = Associator(plant, cam, 1, AssociationParams(direction=direction, init=init))
    rng = np.random.default_rng(seed)
    out = {"ok": 0, "bad": 0, "neighbour": 0, "bad_frames": [], "status": [], "frames": []}
    for k, pose in enumerate(poses):
        if shift_at is not None and k == shift_at:
            assoc.shift_ids(1)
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



def test_bench_end_init_needs_the_predicted_pose_to_agree(world):
    # a weak detector's first detection of a line looks like a row end; the model end column
    # projected with the predicted pose must be within init_max_offset_m of the detected end
    from inspector.types import Pose

    plant, cam = world
    poses = scenes.flight_poses(plant, 1, -8.0, 0.33, 6, standoff_m=16, wobble_deg=0.0)
    axis = plant.row_axis(1)
    for shift_m, expect_init in ((0.0, True), (2.0, True), (10.0, False)):
        assoc = Associator(plant, cam, 1, AssociationParams(init="end"))
        rng = np.random.default_rng(0)
        inited = False
        for k, pose in enumerate(poses):
            tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
            dets = scenes.detections_from_truth(tf, rng, noise_px=0.5, drop_p=0.0, n_false=0, cam=cam)
            pred = Pose(pose.r_world_from_cam, pose.position_m + shift_m * axis)
            a = assoc.update(k, k / 3.0, dets, scenes.render(plant, cam, pose, seed=k), pred)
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

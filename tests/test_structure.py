"""Structure inference on projected truth quads of a plant with neighbouring rows."""

import numpy as np
import pytest

from tests import scenes
from inspector.vision.structure import fit_lines, group_rows, infer_structure, sequence_line


@pytest.fixture(scope="module")
def scene():
    plant = scenes.make_plant()
    cam = scenes.small_camera()
    pose = scenes.flight_poses(plant, 1, 12.0, 0.33, 1, standoff_m=16)[0]
    return plant, cam, pose, scenes.truth_frame(plant, cam, pose)


def test_lines_rows_and_holes_match_truth(scene):
    plant, cam, pose, tf = scene
    rng = np.random.default_rng(0)
    dets, truth = scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=0.05, n_false=3, cam=cam,
                                               return_truth=True)
    s = infer_structure(dets, cam)
    # every border-cut module is dropped, no false positive survives on a line
    used = [m for ln in s.lines for m in ln.members]
    idx = {id(d): t for d, t in zip(dets, truth)}
    tr = [idx[id(s.detections[m])] for m in used]
    assert all(t >= 0 for t in tr)
    assert all(t in set(tf.visible_idx.tolist()) for t in tr)
    # each line holds modules of exactly one (row, line) and positions follow the true columns
    for ln in s.lines:
        mods = [plant.modules[idx[id(s.detections[m])]] for m in ln.members]
        assert len({(m.row, m.line) for m in mods}) == 1
        chain = [m.bench * 100 + m.col for m in mods]
        assert chain == sorted(chain)
        # holes: a missed module (same bench) advances the position by 2
        for (a, b), (pa, pb) in zip(zip(mods[:-1], mods[1:]), zip(ln.positions[:-1], ln.positions[1:])):
            if a.bench == b.bench:
                assert pb - pa == b.col - a.col
    # rows group lines of the same physical row
    for g in s.rows:
        rows = {plant.modules[idx[id(s.detections[m])]].row for li in g for m in s.lines[li].members}
        assert len(rows) == 1
    assert len(s.rows) == 3


def test_gap_candidates_cover_true_bench_gaps(scene):
    plant, cam, pose, tf = scene
    dets = scenes.detections_from_truth(tf, np.random.default_rng(1), noise_px=0.5, cam=cam)
    s = infer_structure(dets, cam)
    n_true = 0
    # per line: the spacings crossing a bench boundary are exactly the gap candidates
    for li, ln in enumerate(s.lines):
        benches = []
        for m in ln.members:
            c = np.asarray(s.detections[m].center_px)
            i = tf.visible_idx[np.argmin(np.linalg.norm(tf.visible_px.mean(axis=1) - c, axis=1))]
            benches.append(plant.modules[i].bench)
        crossing = {k for k in range(len(benches) - 1) if benches[k] != benches[k + 1]}
        cands = {c.a for c in s.gap_candidates if c.line == li and not c.wide}
        assert crossing == cands
        n_true += len(crossing)
    assert n_true >= 4


def test_sequence_line_rules():
    w = np.full(6, 40.0)
    t = np.cumsum([0, 41, 41, 66, 41, 82])  # joint, joint, gap (1.6), joint, hole (2.0)
    pos, sp = sequence_line(t, w, 0.1)
    assert [s.kind for s in sp] == ["joint", "joint", "gap", "joint", "wide"]
    assert pos == (0, 1, 2, 3, 4, 6)


def test_ransac_is_deterministic_and_separates_lines():
    rng = np.random.default_rng(5)
    x = np.arange(0, 600, 40.0)
    pts = np.concatenate([np.stack([x, 100 + 0.05 * x], 1), np.stack([x + 20, 190 + 0.05 * x], 1)])
    pts += rng.normal(0, 1.0, pts.shape)
    pts = np.vstack([pts, [[300, 145]]])  # an outlier between the lines
    a = fit_lines(pts, 0.2 * 80, np.array([1.0, 0.0]), seed=3)
    b = fit_lines(pts, 0.2 * 80, np.array([1.0, 0.0]), seed=3)
    assert [list(g) for g in a] == [list(g) for g in b]
    assert sorted(len(g) for g in a) == [len(x), len(x)]
    assert all(len(pts) - 1 not in g for g in a)


def test_group_rows_by_spacing():
    assert group_rows([0.0, 80.0, 250.0, 330.0, 520.0], [78, 78, 78, 78, 78]) == [(0, 1), (2, 3), (4,)]


def test_bad_flight_direction_is_rejected(scene):
    _, cam, _, _ = scene
    with pytest.raises(ValueError, match="flight_dir_px"):
        infer_structure([], cam, (0.0, 0.0))

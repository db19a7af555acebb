"""The sim's truth check of a run folder: ids scored against the truth, the provisional ids of
the frames before the row check scored apart (a hand-made run folder whose truth is known)."""

import json

from inspector.mission.report import truth_check


def _quad(cx, cy, h=20.0):
    return [[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]]


def _run(tmp_path, lines):
    truth = tmp_path / "flight" / "truth"
    truth.mkdir(parents=True)
    rows = ["frame,module_id,u0,v0,u1,v1,u2,v2,u3,v3"]
    for f in (0, 1, 2):
        for mid, cx in (("1-0-0-3", 100.0), ("1-0-0-4", 200.0)):
            rows.append(",".join([str(f), mid] + [f"{v:.1f}" for p in _quad(cx, 300.0) for v in p]))
    (truth / "visible.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "detections.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return tmp_path


def _frame(f, ids, provisional=False, dx=0.0):
    line = {"frame": f, "t_s": f / 3, "gaps": [], "bench_end": False,
            "modules": [{"corners_px": _quad(cx + dx, 300.0), "module_id": mid, "track_id": k, "score": 0.9}
                        for k, (mid, cx) in enumerate(zip(ids, (100.0, 200.0)))]}
    if provisional:
        line["ids_provisional"] = True
    return line


def test_provisional_ids_are_scored_apart(tmp_path):
    # frame 0: the anchor labelled the neighbouring row (row 0 for row 1), provisional; frames 1-2 checked
    run = _run(tmp_path, [_frame(0, ["0-0-0-3", "0-0-0-4"], provisional=True),
                          _frame(1, ["1-0-0-3", "1-0-0-4"]), _frame(2, ["1-0-0-3", "1-0-0-5"])])
    r = truth_check(run)
    assert r["associations_scored"] == 4 and r["association_id_accuracy"] == 0.75
    assert r["provisional_associations_scored"] == 2 and r["provisional_id_accuracy"] == 0.0


def test_a_detection_far_from_every_true_module_is_not_scored(tmp_path):
    run = _run(tmp_path, [_frame(0, ["1-0-0-3", "1-0-0-4"], dx=25.0)])  # 25 px > the 20 px match
    r = truth_check(run)
    assert r["associations_scored"] == 0 and r["association_id_accuracy"] is None
    assert r["provisional_id_accuracy"] is None

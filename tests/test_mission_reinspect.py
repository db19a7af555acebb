"""Targeted re-inspection flown closed loop: `inspector sim MISSION --modules FILE` on the embedded
simulator (one row of three benches with gaps, neighbouring rows, 960x540, edge detector), plus the
segment anchor confirmation and the flown-distance helper on synthetic inputs."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from inspector.estimation.localizer import PoseEstimate
from inspector.mission.inspection import FrameResult
from inspector.mission.reinspect_flight import (SegmentAnchorConfirmation, flight_phase, flown_by_phase_m,
                                                flown_distance_m)
from inspector.plant import LayoutSpec, generate_layout, save_plant
from tests.mission_helpers import run_sim, short_mission

TARGETS = ("1-1-0-2", "1-1-1-4", "1-2-0-3")  # benches 1 and 2 of row 1: the segment starts at gap 0/1


def _result(gaps=(), bench_end=False, status="pnp", plausible=True) -> FrameResult:
    est = PoseEstimate(0, 0.0, None, None, None, 10, 1.0, status)
    return FrameResult(0, 0.0, est, 10, 10, bench_end, "tracking", 0, None, 1.0, 2.0, plausible=plausible,
                       gaps=tuple(gaps))


def test_gap_confirmation_counts_only_the_planned_gap():
    c = SegmentAnchorConfirmation(3, "bench_gap", (0, 1))
    for r in (_result([(1, 2)]), _result([(0, 1)], status="rejected"), _result([(0, 1)], plausible=False),
              _result(bench_end=True)):
        c.update(r)
    assert c.count == 0 and not c.confirmed
    c.update(_result([(0, 1)]))
    c.update(_result([(1, 2), (0, 1)]))
    assert not c.confirmed
    c.update(_result([(0, 1)]))
    assert c.confirmed and c.count == 3
    e = SegmentAnchorConfirmation(2, "bench_end", (2, 2))
    e.update(_result([(0, 1)]))
    e.update(_result(bench_end=True))
    assert not e.confirmed
    e.update(_result(bench_end=True))
    assert e.confirmed
    with pytest.raises(Exception, match="anchor_type"):
        SegmentAnchorConfirmation(2, "gap", (0, 1))


def test_flown_distance_integrates_the_telemetry_velocity(tmp_path):
    # 10 s east at 2 m/s, then 5 s up at 1 m/s: 25 m
    with open(tmp_path / "telemetry.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "lat_deg", "lon_deg", "alt_m", "vn_m_s", "ve_m_s", "vd_m_s"])
        for t in np.arange(0.0, 15.0 + 1e-9, 0.05):
            ve, vd = (2.0, 0.0) if t < 10.0 else (0.0, -1.0)
            w.writerow([f"{t:.2f}", 50.0, 14.0, 300.0, 0.0, ve, vd])
    assert flown_distance_m(tmp_path) == pytest.approx(25.0, abs=0.1)


def test_flown_distance_by_phase_follows_the_controller_states(tmp_path):
    # 1 m/s throughout; states: preflight 0-2 s, takeoff 2-5, transit 5-9, anchor 9-10, row check 10-11,
    # pass/dive/close-up 11-20, transit to segment 2 20-22, close-up 22-25, transit home 25-28, landing 28-30
    with open(tmp_path / "telemetry.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "lat_deg", "lon_deg", "alt_m", "vn_m_s", "ve_m_s", "vd_m_s"])
        for t in np.arange(0.0, 30.0 + 1e-9, 0.01):
            w.writerow([f"{t:.2f}", 50.0, 14.0, 300.0, 0.6, 0.8, 0.0])
    states = [(0.0, "preflight"), (2.0, "takeoff"), (5.0, "transit to segment 1 (row 1)"), (9.0, "anchor segment 1"),
              (10.0, "anchor segment 1 row check"), (11.0, "inspect"), (14.0, "row 1 dive"),
              (16.0, "row 1 close-up 1-6-0-5"), (20.0, "transit to segment 2 (row 1)"), (22.0, "row 1 close-up 1-3-0-3"),
              (25.0, "transit home"), (28.0, "landing")]
    (tmp_path / "events.log").write_text("".join(f"00:00:00.000 t={t:9.3f} state -> {st}\n" for t, st in states)
                                         + "00:00:00.000 t=   12.000 frame 3: a note, not a state\n")
    by = flown_by_phase_m(tmp_path)
    assert by == pytest.approx({"takeoff": 3.0, "transit": 6.0, "anchor": 2.0, "closed_loop": 12.0, "return": 5.0},
                               abs=0.02)
    assert sum(by.values()) == pytest.approx(flown_distance_m(tmp_path) - 2.0, abs=0.05)  # preflight not counted
    assert flight_phase("return") == flight_phase("landing") == "return" and flight_phase("preflight") is None
    assert flight_phase("transit to row 1") == "transit" and flight_phase("row 1 done") == "closed_loop"


def _mission(folder: Path) -> tuple[Path, Path]:
    toml = short_mission(folder)
    cols = (6, 6, 6)
    spec = LayoutSpec(benches_cols=(cols, cols, cols), lines_per_bench=2, orientation="portrait", row_pitch_m=7.5,
                      first_row_origin_m=(-sum(cols) / 2.0 - 1.2, -7.5, 0.0))
    save_plant(generate_layout(spec, "reinspect", (14.4012, 50.1034, 300.0)), folder / "reinspect.geojson")
    toml.write_text(toml.read_text().replace('plant = "short.geojson"', 'plant = "reinspect.geojson"')
                    .replace('name = "short"', 'name = "reinspect"'))
    targets = folder / "targets.txt"
    targets.write_text("# suspects\n" + "\n".join(TARGETS) + "\n")
    return toml, targets


def test_reinspection_flight_closeups_verified(tmp_path):
    """Close-ups at 10 mm/px (planned 9.0 mm/px at 6.1 m: 960x540, fx 679 px; the 5 mm/px default
    would need 3.1 m, inside the 4 m clearance); the segment pass at the re-inspection's default 15 m."""
    toml, targets = _mission(tmp_path / "m")
    out = tmp_path / "run"
    rc, s, log = run_sim(toml, out, "--modules", str(targets), "--closeup-gsd", "10",
                         timeout_s=300.0)
    assert s, log[-3000:]
    assert s["landed"] and s["outcome"] == "completed", log[-3000:]
    ri = s["reinspection"]
    assert [c["module_id"] for c in ri["closeups"]] == list(TARGETS)
    for c in ri["closeups"]:
        assert c["saved"] and c["state"] == "done", c
        assert c["gsd_mm_px"] <= 10.0 + 1e-9 and c["view_angle_deg"] <= 30.0, c
        assert c["verified"], c  # the detection the patch was cut from is that module (sim truth)
    assert ri["closeups_wrong"] == 0
    # every close-up patch is in the store's patches under the plan's id
    with open(out / "closeups.csv") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        assert (out / "patches" / r["module_id"] / f"{int(r['frame']):06d}.png").exists(), r
    # the segment started at the planned bench gap
    assert ri["segments"][0]["anchor_type"] == "bench_gap" and ri["segments"][0]["anchor_benches"] == [0, 1]
    assert ri["anchors_confirmed"] and ri["anchors_confirmed"][0]["anchor_benches"] == [0, 1]
    ev = (out / "events.log").read_text()
    assert "segment 1 anchor confirmed: bench_gap 0/1 of row 1" in ev
    assert ev.index("anchor confirmed") < ev.index("close-up 1-1-0-2: saved")
    # the row check at the anchor (gimbal steeply down) kept row 1, and the pass ids are right
    chk = ri["row_checks"][0]
    assert chk["frames"] >= 1 and chk["shift"] == 0, chk
    assert "segment 1 row check: row 1 confirmed" in ev
    assert s["association_id_accuracy"] >= 0.99, s["association_id_accuracy"]
    # distances reported: flown (telemetry) and the plans
    assert math.isfinite(ri["flown_distance_m"]) and ri["flown_distance_m"] > 0.5 * ri["plan_distance_m"]
    assert ri["full_row_plan_distance_m"] > 0
    assert s["success"] and rc == 0
    from inspector.mission.reinspection import read_reinspection

    rplan = read_reinspection(out / "plan.geojson")
    assert rplan.targets == TARGETS and rplan.segments[0].anchor_benches == (0, 1)
    # the return: the plan's rule flown in offboard (level at the last close-up's height, which clears the
    # plant, to above home), then landed; no RTL climb to the pass height + 3 m first
    assert "planned return: level at z =" in ev and "above home: landing" in ev and "returning to launch" not in ev
    from inspector.mission.planner import clear_height_m
    from inspector.plant import load_plant

    ret = rplan.plan.transit[-1]
    ret_z = max(rplan.plan.rows[-1].end_m[2],
                clear_height_m(load_plant(out / "plant.geojson"), rplan.plan.params.return_clearance_m))
    assert ret.kind == "return" and ret.points_m[-2][2] == pytest.approx(ret_z)
    rtl_extra = 2.0 * (max(r.anchor_view_m[2] for r in rplan.plan.rows) + 3.0 - ret_z)
    assert rtl_extra > 10.0  # what the RTL climb would add up and down
    flown_ret = s["flown_by_phase_m"]["return"]
    assert 0.8 * ret.distance_m < flown_ret < ret.distance_m + 0.5 * rtl_extra, (flown_ret, ret.distance_m)
    assert sum(s["flown_by_phase_m"].values()) == pytest.approx(s["flown_distance_m"], abs=1.0)


def _row_check_scene(n_rows: int, row: int, wrong_by: int, back_m: float = 12.7,
                     check_pitches_deg: tuple[float, ...] = (-72.0, -46.0), seed: int = 3):
    """A PPA2-like plant (rows 7.45 m apart, 2 portrait lines), the camera `back_m` in front of `row`
    at the pass attitude (frame A, pitch -59 deg) and then pitched down and up from the same spot
    (the check frames, as the flight's default tilts of -13/+13 deg); the anchor association labels
    row ``row - wrong_by`` with the ids of `row`. Check detections: 80 % recall, 1 px noise."""
    from inspector.camera import camera_rotation_from_gimbal, h20t_wide_1080p, project_points
    from inspector.types import Pose

    spec = LayoutSpec(benches_cols=((12, 12, 12),) * n_rows, lines_per_bench=2, row_pitch_m=7.45,
                      bench_gap_m=1.2, azimuth_deg=180.0)
    plant = generate_layout(spec, "rowcheck", (14.0, 50.0, 300.0))
    cam = h20t_wide_1080p()
    rng = np.random.default_rng(seed)
    rc = plant.centers_m[np.asarray(plant.row_modules(row))]
    pos = np.array([rc[:, 0].mean(), rc[:, 1].mean() - back_m, rc[:, 2].mean() + 12.8])
    r_a = camera_rotation_from_gimbal(0.0, -59.0)
    seen = row - wrong_by
    idx = np.asarray(plant.row_modules(seen))
    uv, depth = project_points(cam, Pose(r_a, pos), plant.centers_m[idx])
    ok = (depth > 0) & (uv[:, 0] > 0) & (uv[:, 0] < cam.width) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height)
    ids = ["-".join([str(row)] + plant.ids[i].split("-")[1:]) for i in idx[ok]]
    px = uv[ok] + rng.normal(0.0, 0.5, (int(ok.sum()), 2))
    wld = plant.centers_m[[plant.index(m) for m in ids]]
    checks = []
    for pitch in check_pitches_deg:
        r_b = camera_rotation_from_gimbal(0.0, pitch)
        uvb, db = project_points(cam, Pose(r_b, pos), plant.centers_m)
        vis = (db > 0) & (uvb[:, 0] > 0) & (uvb[:, 0] < cam.width) & (uvb[:, 1] > 0) & (uvb[:, 1] < cam.height)
        keep = vis & (rng.random(len(vis)) > 0.2)  # 80 % recall, as the U-Net on PPA2
        checks.append((r_b, uvb[keep] + rng.normal(0.0, 1.0, (int(keep.sum()), 2))))
    return plant, cam, pos, r_a, ids, px, wld, checks


def _decide(plant, cam, row, r_a, ids, px, wld, checks, tel_err_deg: float = 0.8):
    from scipy.spatial.transform import Rotation

    from inspector.mission.row_check import RowCheck

    # the telemetry attitude is off by tel_err_deg (the same gimbal error in every frame)
    err = Rotation.from_euler("zx", [tel_err_deg, 0.5 * tel_err_deg], degrees=True).as_matrix()
    chk = RowCheck(plant, cam, row)
    hyps = chk.hypotheses(ids, px, wld, err @ r_a)
    for r_b, dets in checks:
        hyps = [chk.scored(h, chk.score(chk.moved_pose(h, err @ r_a, err @ r_b, np.zeros(3)), dets)) for h in hyps]
    return chk.decide(hyps), {h.shift: round(h.score, 3) for h in hyps}


@pytest.mark.parametrize("wrong_by, back_m", [(1, 12.7), (0, 12.7), (0, 2.7), (-1, 2.7)])
def test_row_check_finds_the_row_from_the_plant_edge(wrong_by, back_m):
    # PPA2 in the sim (seed 2): GNSS + model error 5.0 m across a 7.45 m row pitch, the segment
    # anchored on the gap of row 0 and every id was one row off; from the plant's front row the steep
    # check frame holds the ground in front of row 0, where a wrong labelling predicts modules (the
    # drone 5 m short of the 7.7 m planned pass point: 12.7 m), or row 0, which a labelling one row
    # back leaves without a model row (5 m past it: 2.7 m)
    plant, cam, pos, r_a, ids, px, wld, checks = _row_check_scene(3, 1, wrong_by, back_m)
    best, scores = _decide(plant, cam, 1, r_a, ids, px, wld, checks)
    assert best is not None and best.shift == -wrong_by, scores
    # the corrected pose is the camera's, within half a module width (0.8 deg attitude error traded)
    assert np.linalg.norm(best.pose.position_m - pos) < 0.5
    assert scores[-wrong_by] > 0.7


def test_row_check_keeps_the_association_without_an_edge_in_view():
    # the middle of a wide plant: every labelling explains the check frame alike, nothing changes
    plant, cam, pos, r_a, ids, px, wld, checks = _row_check_scene(9, 5, 1)
    best, scores = _decide(plant, cam, 5, r_a, ids, px, wld, checks)
    assert best is not None and best.shift == 0, scores


def test_row_check_decision_rule():
    from inspector.mission.row_check import RowCheck, RowHypothesis
    from inspector.types import Pose

    plant, cam, *_ = _row_check_scene(3, 1, 0)
    chk = RowCheck(plant, cam, 1)
    p = Pose(np.eye(3), np.zeros(3))

    def h(shift, hit, expl, n=100):  # n predicted and n detected
        return RowHypothesis(shift, p, np.zeros(3), n, hit, n, expl)

    # the PPA2 flight's scores (seed 2, ids one row off): 0.83 against 0.72 -> moved
    assert chk.decide([h(-1, 83, 83), h(0, 72, 72), h(1, 52, 52)]).shift == -1
    # a small gain, or one that leaves most of the mismatches, keeps the association
    assert chk.decide([h(-1, 75, 75), h(0, 72, 72)]).shift == 0
    assert chk.decide([h(-1, 46, 46), h(0, 40, 40)]).shift == 0  # 0.54 / 0.60 of the misses
    assert chk.decide([h(-1, 90, 90), h(0, 90, 90)]).shift == 0  # a tie (no edge in view)
    assert chk.decide([h(1, 90, 90)]) is None  # no hypothesis for the association as it is
    with pytest.raises(Exception, match="shifts"):
        RowCheck(plant, cam, 1, shifts=(1,))


def _rect_detection(cx, cy, w, h):
    from inspector.types import ModuleDetection

    c = np.array([[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2], [cx + w / 2, cy + h / 2], [cx - w / 2, cy + h / 2]])
    return ModuleDetection(c, np.array([cx, cy]), (float(w), float(h)), 0.0, 0.9)


def test_closeup_detection_skips_fragments_of_the_module():
    # PPA2 close-ups at 6 m (U-Net, lighter benches): the projected module 220x430 px; a 133x105 px
    # fragment lies nearer its projected centre than the whole module's detection
    from inspector.mission.reinspect_flight import closeup_detection
    from inspector.types import Detections

    proj = np.array([[914.0, 340.0], [1138.0, 340.0], [1138.0, 778.0], [914.0, 778.0]])  # centre (1026, 559)
    frag = _rect_detection(1030.0, 600.0, 133.0, 105.0)
    whole = _rect_detection(1046.0, 575.0, 231.0, 445.0)  # 26 px off, 5 % larger
    neighbour = _rect_detection(1026.0 + 240.0, 559.0, 225.0, 435.0)
    dets = Detections((frag, neighbour, whole), {}, "unet")
    assert closeup_detection(dets, proj) == 2
    assert closeup_detection(Detections((frag, neighbour), {}, "unet"), proj) is None  # no patch this frame
    assert closeup_detection(Detections((), {}, "unet"), proj) is None
    # a truncated detection (PPA2: 281x370 px, aspect 1.32 against 1.97) does not qualify either
    trunc = _rect_detection(1026.0 + 10.0, 559.0 + 40.0, 281.0, 370.0)
    assert closeup_detection(Detections((trunc,), {}, "unet"), proj) is None
    assert closeup_detection(Detections((trunc, whole), {}, "unet"), proj) == 1
    # a detection of the right size but more than half a module width away is another module
    assert closeup_detection(Detections((_rect_detection(1026.0 + 120.0, 559.0, 225.0, 435.0),), {}, "unet"),
                             proj) is None


def test_closeup_truth_accepts_a_truncated_detection_of_the_module_not_its_neighbour(tmp_path):
    """Close-up scale: modules 230x470 px side by side. A detection missing the top tenth of the
    module (centre 20-30 px off: the PPA2 10-module flight, 2026-12-23) is that module; one centred
    on the neighbour, or on the gap between them, is not."""
    import json

    from inspector.mission.reinspect_flight import closeup_truth

    def quad(u0, v0, w=230.0, h=470.0):
        return [[u0, v0], [u0 + w, v0], [u0 + w, v0 + h], [u0, v0 + h]]

    truth = {"1-4-0-19": quad(736, 450), "1-4-0-20": quad(966, 450), "1-4-0-21": quad(1196, 450),
             "1-4-0-22": quad(1426, 450)}
    (tmp_path / "flight" / "truth").mkdir(parents=True)
    with open(tmp_path / "flight" / "truth" / "visible.csv", "w") as fh:
        fh.write("frame,module_id,u0,v0,u1,v1,u2,v2,u3,v3\n")
        for f in (1, 2, 3, 4):
            for mid, q in truth.items():
                fh.write(f"{f},{mid}," + ",".join(f"{x:g}" for p in q for x in p) + "\n")
    cases = {1: ("1-4-0-20", quad(966, 510, h=410)),     # truncated at the top: centre 30 px low
             2: ("1-4-0-21", quad(966, 450)),            # claims 21, shows 20
             3: ("1-4-0-19", quad(856, 450)),            # across the joint of 19 and 20, nearer 20
             4: ("1-4-0-22", quad(1428, 452))}           # whole, 3 px off
    with open(tmp_path / "closeups.csv", "w") as fh:
        fh.write("module_id,frame,saved\n")
        for f, (mid, _) in cases.items():
            fh.write(f"{mid},{f},True\n")
    with open(tmp_path / "detections.jsonl", "w") as fh:
        for f, (mid, q) in cases.items():
            fh.write(json.dumps({"frame": f, "modules": [{"module_id": mid, "corners_px": q}]}) + "\n")
    assert closeup_truth(tmp_path) == {"1-4-0-20": True, "1-4-0-21": False, "1-4-0-19": False, "1-4-0-22": True}
    # the outline alone (no centre radius) gives the same verdicts: it is what accepts the
    # truncated detection (its centre is 30 px off, beyond the pass frames' 20 px)
    assert closeup_truth(tmp_path, match_px=0.0) == {"1-4-0-20": True, "1-4-0-21": False, "1-4-0-19": False,
                                                       "1-4-0-22": True}

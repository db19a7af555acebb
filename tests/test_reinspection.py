"""Targeted re-inspection: target lists, segment/anchor choice, close-ups, hold logic, plan files,
association from a bench gap on the PPA2 geometry, and `inspector plan --modules`."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dataclasses import replace

from inspector.camera import camera_rotation_from_gimbal, project_points
from inspector.errors import ConfigError, PlanningError
from inspector.mission.plan_io import read_plan
from inspector.mission.planner import evaluate_viewpoint, planner_from_mission
from inspector.mission.reinspection import (
    CloseupHold,
    Hold,
    ReinspectionParams,
    closeup_patch_ok,
    hover_shadow_on_module,
    read_reinspection,
    read_targets,
    reinspection_planner_from_mission,
    segment_association_params,
    segment_legs,
    write_reinspection,
)
from inspector.types import Pose
from inspector.vision.patches import PatchQuality, view_geometry

ROOT = Path(__file__).resolve().parents[1]
PPA2 = ROOT / "missions" / "ppa2.toml"
pytestmark = pytest.mark.skipif(not PPA2.exists(), reason="missions/ppa2.toml missing")

# 10 modules over 4 benches (3, 4, 6, 7) of the inspected row 1 of PPA2
TEN = ("1-3-0-3", "1-3-1-12", "1-4-0-20", "1-6-0-5", "1-6-1-6", "1-7-0-11", "1-7-1-2", "1-3-0-21", "1-4-1-9",
       "1-6-0-15")
# the same count over 4 benches spread along the whole row
SPREAD = ("1-1-0-3", "1-1-1-12", "1-1-0-20", "1-3-0-5", "1-3-1-6", "1-6-0-11", "1-6-1-2", "1-6-0-21", "1-8-1-9",
          "1-8-0-15")


@pytest.fixture(scope="module")
def mission():
    from inspector.config import load_mission

    cfg = load_mission(PPA2)
    rp = reinspection_planner_from_mission(cfg)
    full = planner_from_mission(cfg, plant=rp.plant).plan(cfg.mission.time)
    return cfg, rp, full


@pytest.fixture(scope="module")
def ten(mission):
    cfg, rp, _ = mission
    return rp.plan(TEN, cfg.mission.time)


# --------------------------------------------------------------------------- target lists


def test_read_targets_text_csv_geojson_and_folder(mission, tmp_path):
    plant = mission[1].plant
    txt = tmp_path / "t.txt"
    txt.write_text("# suspects\n\n1-3-0-3\n1-3-1-12   # hot spot\n1-3-0-3\n")
    t = read_targets(txt, plant)
    assert t.ids == ("1-3-0-3", "1-3-1-12") and t.origins == ("line 3", "line 4")
    # patches.csv of a run: repeated module ids, extra columns
    run = tmp_path / "run"
    run.mkdir()
    with open(run / "patches.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["module_id", "frame", "valid"])
        w.writerows([["1-4-0-20", 3, 1], ["1-4-0-20", 4, 1], ["1-6-0-5", 9, 0]])
    assert read_targets(run / "patches.csv", plant).ids == ("1-4-0-20", "1-6-0-5")
    assert read_targets(run / "patches.csv", plant, where=("valid=0",)).ids == ("1-6-0-5",)
    assert read_targets(run, plant).ids == ("1-4-0-20", "1-6-0-5")  # folder: patches.csv
    # coverage.geojson: re-fly what is missing; a defect tool's feature with only a Point geometry
    lon, lat, _ = plant.frame.to_geodetic(plant.centers_m[[plant.index("1-7-1-2")]])
    cov = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": None, "properties": {"id": "1-3-0-3", "status": "ok"}},
        {"type": "Feature", "geometry": None, "properties": {"id": "1-3-1-12", "status": "missing"}},
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lon[0]), float(lat[0])]},
         "properties": {"defect": "hotspot", "status": "missing"}}]}
    (run / "coverage.geojson").write_text(json.dumps(cov))
    assert read_targets(run / "coverage.geojson", plant, where=("status=missing",)).ids == ("1-3-1-12", "1-7-1-2")
    assert read_targets(run, plant).ids == ("1-3-0-3", "1-3-1-12", "1-7-1-2")  # folder prefers coverage.geojson


def test_read_targets_errors_name_file_line_and_id(mission, tmp_path):
    plant = mission[1].plant
    f = tmp_path / "bad.txt"
    f.write_text("1-3-0-3\n1-42-0-3\nhello\n")
    with pytest.raises(ConfigError) as e:
        read_targets(f, plant)
    msg = str(e.value)
    assert str(f) in msg and "line 2: module '1-42-0-3' is not in plant" in msg and "line 3: 'hello' is not a module id" in msg
    c = tmp_path / "bad.csv"
    c.write_text("name,score\nx,1\n")
    with pytest.raises(ConfigError, match="no module id column"):
        read_targets(c, plant)
    e2 = tmp_path / "empty.txt"
    e2.write_text("# nothing\n")
    with pytest.raises(ConfigError, match="no module ids"):
        read_targets(e2, plant)
    with pytest.raises(ConfigError, match="needs a GeoJSON or CSV|need a GeoJSON or CSV"):
        read_targets(f, plant, where=("status=missing",))
    g = tmp_path / "far.geojson"
    g.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [0.0, 0.0]}, "properties": {}}]}))
    with pytest.raises(ConfigError, match="feature 0 .* is on no module"):
        read_targets(g, plant)
    with pytest.raises(ConfigError, match="file not found"):
        read_targets(tmp_path / "nope.txt", plant)


# --------------------------------------------------------------------------- planning PPA2


def test_ten_modules_on_four_benches_start_at_gaps_with_closeups_at_the_gsd_target(mission, ten):
    cfg, rp, full = mission
    plant = rp.plant
    assert ten.ok, (ten.plan.refusals, ten.refusals)
    # only the benches with listed modules are flown, each segment from a bench gap
    flown = sorted(b for s in ten.segments for b in s.benches)
    assert flown == [3, 4, 6, 7]
    assert [s.anchor_type for s in ten.segments] == ["bench_gap"] * len(ten.segments)
    assert all(r.anchor_type == "bench_gap" for r in ten.plan.rows)
    for s in ten.segments:
        lo, hi = min(s.benches), max(s.benches)
        assert s.anchor_benches in ((lo - 1, lo), (hi, hi + 1))
        # the start is the gap's viewpoint: the gap centre projects to the image centre
        gap = next(g for g in plant.bench_gaps(s.row) if (g.bench_a, g.bench_b) == s.anchor_benches)
        seg_rp = ten.plan.rows[s.index]
        pose = Pose(camera_rotation_from_gimbal(seg_rp.yaw_deg, seg_rp.gimbal_pitch_deg, 0.0), np.asarray(s.start_m))
        uv, depth = project_points(rp.camera, pose, gap.center_m[None])
        assert depth[0] > 0 and np.hypot(uv[0, 0] - rp.camera.cx, uv[0, 1] - rp.camera.cy) < 0.05 * rp.camera.width
    # a close-up per listed module, meeting the GSD target and the view/glare/shadow rules
    assert sorted(c.module_id for c in ten.closeups) == sorted(TEN)
    p = rp.params
    for c in ten.closeups:
        m = plant.module(c.module_id)
        corners = plant.corners_m[plant.index(c.module_id)]
        look = plant.centers_m[plant.index(c.module_id)] - np.asarray(c.viewpoint_m)
        pose = Pose(camera_rotation_from_gimbal(c.yaw_deg, c.gimbal_pitch_deg, 0.0), np.asarray(c.viewpoint_m))
        assert np.degrees(np.arccos(np.clip(pose.r_world_from_cam[:, 2] @ look / np.linalg.norm(look), -1, 1))) < 0.1
        dist, view, gsd = view_geometry(pose, corners, rp.camera.fx)
        assert gsd <= 5.0 and gsd == pytest.approx(c.gsd_mm_px, abs=0.05)
        assert dist >= ReinspectionParams().closeup_min_distance_m
        sun = _sun(rp, cfg, c.t_start_s)
        chk = evaluate_viewpoint(c.viewpoint_m, corners.mean(axis=0), m.normal, sun, replace(p, standoff_min_m=4.0))
        assert chk.valid, chk.reason
        assert not hover_shadow_on_module(c.viewpoint_m, corners, sun, p.shadow_clearance_m)
        # the whole module is in the frame
        uv, depth = project_points(rp.camera, pose, corners)
        assert (depth > 0).all() and (uv >= 0).all() and (uv[:, 0] < rp.camera.width).all() and (uv[:, 1] < rp.camera.height).all()
    # distances, printed for the report (measured, not asserted beyond what holds)
    print(f"\nPPA2 10 modules / benches 3,4,6,7: re-inspection {ten.plan.total_distance_m:.1f} m "
          f"(closed loop {ten.plan.inspection_distance_m:.1f} + transit {ten.plan.transit_distance_m:.1f}), "
          f"full-row mission {full.total_distance_m:.1f} m, ratio {ten.plan.total_distance_m / full.total_distance_m:.3f}")
    # the goal: less than half the full-row mission flown from the same home under the same rules
    assert np.allclose(ten.plan.home_m, full.home_m)
    assert ten.plan.total_distance_m < 0.5 * full.total_distance_m
    # the segments' pass at the re-inspection standoff obeys the planner's row rules
    for row_plan in ten.plan.rows:
        assert row_plan.standoff_m == pytest.approx(ReinspectionParams().pass_standoff_m)
        assert row_plan.view_angle_deg <= p.max_view_angle_deg
        assert row_plan.glare_margin_deg >= p.glare_margin_deg and row_plan.shadow_margin_deg >= p.shadow_margin_deg
    # a segment ends at its last close-up (cover="targets")
    for s in ten.segments:
        last = next(c for c in ten.closeups if c.module_id == s.targets[-1])
        assert np.allclose(s.end_m, last.viewpoint_m) and s.waypoints[-1].kind == "end"


def _sun(rp, cfg, t_s):
    from datetime import timedelta

    from inspector.mission.planner import Planner

    pl = Planner(rp.plant, rp.camera, rp.params, rows=[1])
    return pl.sun_at(cfg.mission.time + timedelta(seconds=t_s)).direction_enu


# worst case: targets on both end benches of the row
WORST = ("1-0-0-3", "1-0-1-12", "1-0-0-20", "1-3-0-5", "1-3-1-6", "1-6-0-11", "1-6-1-2", "1-6-0-21", "1-9-1-9",
         "1-9-0-19")


def test_spread_benches_distance_is_reported(mission):
    from inspector.mission.reinspection import ReinspectionPlanner

    cfg, rp, full = mission
    old = ReinspectionPlanner(rp.plant, rp.camera, rp.params, ReinspectionParams(pass_standoff_m=0, cover="benches"))
    for name, ids in (("benches 1,3,6,8", SPREAD), ("benches 0,3,6,9 (worst)", WORST)):
        r = rp.plan(ids, cfg.mission.time)
        assert r.ok and [s.anchor_type for s in r.segments] == ["bench_gap"] * 4
        assert len(r.closeups) == 10
        ratio = r.plan.total_distance_m / full.total_distance_m
        print(f"\nPPA2 10 modules / {name}: re-inspection {r.plan.total_distance_m:.1f} m "
              f"(closed loop {r.plan.inspection_distance_m:.1f} + transit {r.plan.transit_distance_m:.1f}), "
              f"full-row mission {full.total_distance_m:.1f} m, ratio {ratio:.3f}")
        # shorter than whole benches at the mission standoff (with targets at both row ends it is
        # about the full row's distance: docs/reinspection.md)
        assert r.plan.total_distance_m < old.plan(ids, cfg.mission.time).plan.total_distance_m


def test_cover_benches_mission_standoff_reproduces_whole_bench_segments(mission):
    from inspector.mission.reinspection import ReinspectionPlanner

    cfg, rp, full = mission
    old = ReinspectionPlanner(rp.plant, rp.camera, rp.params, ReinspectionParams(pass_standoff_m=0, cover="benches"))
    r = old.plan(TEN, cfg.mission.time)
    gaps = {(g.bench_a, g.bench_b): g for g in rp.plant.bench_gaps(1)}
    for s in r.segments:
        assert r.plan.rows[s.index].standoff_m == pytest.approx(23.0)
        # the segment runs on to the far boundary: the gap on the other side of its benches
        lo, hi = min(s.benches), max(s.benches)
        far = (hi, hi + 1) if s.anchor_benches == (lo - 1, lo) else (lo - 1, lo)
        ends = [np.asarray(s.start_m), np.asarray(s.end_m)]
        along = [float(np.dot(e - gaps[ab].center_m, rp.plant.row_axis(1))) for e, ab in zip(ends, (s.anchor_benches, far))]
        assert np.allclose(along, 0.0, atol=0.1)  # the pass line follows the row ends, not the horizontal axis
    new = rp.plan(TEN, cfg.mission.time)
    assert new.plan.total_distance_m < r.plan.total_distance_m


def test_pass_standoff_breaking_the_rules_falls_back_to_the_mission_standoff(mission):
    from inspector.mission.reinspection import ReinspectionPlanner

    cfg, rp, _ = mission
    # at 5 m the bench does not fit bench_fill_max of the image: the row rule refuses the pass
    r = ReinspectionPlanner(rp.plant, rp.camera, rp.params, ReinspectionParams(pass_standoff_m=5.0)).plan(
        ("1-3-0-3",), cfg.mission.time)
    assert r.ok and r.plan.rows[0].standoff_m == pytest.approx(23.0)
    assert any("flown at the mission's 23 m" in w for w in r.plan.warnings)
    with pytest.raises(PlanningError, match="cover"):
        ReinspectionParams(cover="all")


def test_bench_end_only_when_it_is_the_nearer_start(mission):
    cfg, rp, _ = mission
    plant = rp.plant
    ids = ("1-0-0-4", "1-1-1-10")  # benches 0 and 1: one segment between the row's left end and gap 1/2
    r = rp.plan(ids, cfg.mission.time)  # home in front of the row middle: the gap is nearer
    (s,) = r.segments
    assert s.anchor_type == "bench_gap" and s.anchor_benches == (1, 2) and s.direction == -1
    left_end = np.asarray(plant.bench(1, 0).left_end_m)
    home_left = left_end + np.array([-10.0, -20.0, -left_end[2]])  # take off beyond the row's left end
    from inspector.mission.reinspection import ReinspectionPlanner

    r2 = ReinspectionPlanner(plant, rp.camera, rp.params, home_m=home_left).plan(ids, cfg.mission.time)
    (s2,) = r2.segments
    assert s2.anchor_type == "bench_end" and s2.direction == 1 and s2.anchor_benches == (0, 0)
    assert r2.plan.rows[0].anchor_module_ids == tuple(plant.ids[i] for i in plant.bench(1, 0).grid[:, 0])
    # nearer indeed: from home, the bench-end start is closer than the gap start
    assert np.linalg.norm(np.subtract(s2.start_m, home_left)) < np.linalg.norm(np.subtract(s2.end_m, home_left))


def test_segment_legs_holds_and_association_params(ten):
    for s in ten.segments:
        legs = segment_legs(s, ten.closeups)
        holds = [x.closeup.module_id for x in legs if isinstance(x, Hold)]
        assert holds == [m for m in s.targets]
        tracks = [x for x in legs if not isinstance(x, Hold)]
        for a, b in zip(tracks[:-1], tracks[1:]):
            assert np.allclose(a.end_m, b.start_m)
        assert np.allclose(tracks[0].start_m, s.start_m) and np.allclose(tracks[-1].end_m, s.end_m)
        assert sum(t.length_m for t in tracks) == pytest.approx(s.length_m, rel=1e-9)
        ap = segment_association_params(s)
        assert ap.init == "gap" and ap.direction == s.direction


def test_first_dive_leaves_from_the_anchor_where_the_line_clears_the_plant(mission, ten):
    from inspector.mission.planner import clear_height_m
    from inspector.mission.reinspection import ReinspectionPlanner

    cfg, rp, _ = mission
    passing = reinspection_planner_from_mission(cfg, ReinspectionParams(dive_from_anchor=False)).plan(
        TEN, cfg.mission.time)
    clear_z = clear_height_m(rp.plant, rp.params.return_clearance_m)
    saved = 0.0
    for s, s_pass in zip(ten.segments, passing.segments):
        a, p_in, cu = (np.asarray(w.position_m) for w in s_pass.waypoints[:3])
        assert [w.kind for w in s_pass.waypoints[:3]] == ["anchor", "pass", "closeup"]
        # the same segment without the pass leg to the first target's column
        assert [w.kind for w in s.waypoints[:2]] == ["anchor", "closeup"]
        assert np.allclose(s.waypoints[1].position_m, cu) and s.waypoints[1:] == s_pass.waypoints[2:]
        assert min(a[2], cu[2]) >= clear_z  # the straight line stays above the plant's clear height
        leg_saved = np.linalg.norm(p_in - a) + np.linalg.norm(cu - p_in) - np.linalg.norm(cu - a)
        assert s.length_m == pytest.approx(s_pass.length_m - leg_saved, abs=1e-6)
        assert leg_saved > 2.0  # PPA2: 3.2-4.2 m per segment
        saved += leg_saved
    assert ten.plan.total_distance_m == pytest.approx(passing.plan.total_distance_m - saved, abs=1e-6)
    print(f"\nfirst dive from the anchor: plan {ten.plan.total_distance_m:.1f} m, with the pass leg "
          f"{passing.plan.total_distance_m:.1f} m")
    # a first close-up below the clear height keeps the pass leg (the dive descends from the pass line)
    high = ReinspectionPlanner(rp.plant, rp.camera, replace(rp.params, return_clearance_m=12.0),
                               ReinspectionParams()).plan(TEN, cfg.mission.time)
    assert all([w.kind for w in s.waypoints[:3]] == ["anchor", "pass", "closeup"] for s in high.segments)
    with pytest.raises(PlanningError, match="dive_from_anchor"):
        ReinspectionParams(dive_from_anchor="yes")


def _q(gsd, view=5.0, valid=True, in_image=1.0):
    return PatchQuality(6.0, view, gsd, 50.0, 0.0, in_image, valid, "" if valid else "blurred (focus 1.0)")


def test_closeup_hold_settles_accepts_and_times_out(ten):
    c = ten.closeups[0]
    assert closeup_patch_ok(_q(4.8), c) == (True, "")
    assert not closeup_patch_ok(_q(5.3), c)[0] and "GSD" in closeup_patch_ok(_q(5.3), c)[1]
    assert not closeup_patch_ok(_q(4.0, view=40.0), c)[0]
    assert not closeup_patch_ok(_q(4.0, valid=False), c)[0]
    h = CloseupHold(c)
    with pytest.raises(PlanningError):
        h.offer(0.0, _q(4.0))
    h.start(10.0)
    assert h.state(10.2) == "settling" and not h.offer(10.2, _q(4.0))  # before min_hold_s: not counted
    assert not h.offer(11.5, _q(5.6)) and h.state(11.5) == "holding" and "GSD" in h.last_reason
    assert h.offer(12.0, _q(4.6)) and h.state(12.1) == "done"
    h2 = CloseupHold(c)
    h2.start(0.0)
    assert h2.state(c.max_hold_s + 0.1) == "timeout" and not h2.offer(c.max_hold_s + 0.2, _q(4.0))


def test_plan_file_round_trip(ten, tmp_path):
    p = write_reinspection(ten, tmp_path / "plan.geojson")
    back = read_reinspection(p)
    assert back == ten
    base = read_plan(p)  # the plain plan reader still reads the Plan part
    assert base == ten.plan
    doc = json.loads(p.read_text())
    assert sum(f["properties"]["kind"] == "closeup" for f in doc["features"]) == len(TEN)


def test_bad_params_rejected():
    with pytest.raises(PlanningError, match="closeup_gsd_mm_px"):
        ReinspectionParams(closeup_gsd_mm_px=0.0)
    with pytest.raises(PlanningError, match="min_hold_s"):
        ReinspectionParams(min_hold_s=20.0, max_hold_s=10.0)


def test_unreachable_gsd_is_refused_with_reason(mission):
    cfg, rp, _ = mission
    from inspector.mission.reinspection import ReinspectionPlanner

    tight = ReinspectionPlanner(rp.plant, rp.camera, rp.params, ReinspectionParams(closeup_gsd_mm_px=1.0))
    r = tight.plan(("1-3-0-3",), cfg.mission.time)
    assert not r.ok and r.refusals[0].module_id == "1-3-0-3"
    assert "closer than closeup_min_distance_m" in r.refusals[0].reason


# --------------------------------------------------------------------------- association from a gap


def test_association_from_a_planned_gap_start_on_ppa2(mission, ten):
    """Fly the first segment's pass line (anchor at a bench gap, 12 m re-inspection standoff) for
    120 frames in its flight direction with a GNSS-offset predicted pose through
    Associator(init="gap"); score ids on truth. (The dives to the close-ups are not part of it:
    docs/reinspection.md gives the measured association during dives.)"""
    from tests import scenes
    from inspector.vision.association import Associator

    plant = mission[1].plant
    cam = scenes.small_camera()
    seg = ten.segments[0]
    row_plan = ten.plan.rows[seg.index]
    assert row_plan.standoff_m == pytest.approx(ReinspectionParams().pass_standoff_m)
    axis = np.asarray(plant.row_axis(seg.row), float)
    axis = seg.direction * axis / np.linalg.norm(axis)
    r_wc = camera_rotation_from_gimbal(row_plan.yaw_deg, row_plan.gimbal_pitch_deg, 0.0)
    poses = [Pose(r_wc, np.asarray(seg.start_m) + k * 0.33 * axis) for k in range(120)]
    assoc = Associator(plant, cam, seg.row, segment_association_params(seg))
    rng = np.random.default_rng(5)
    gnss_offset_m = np.array([1.5, -1.0, 0.8])  # the predicted pose carries a GNSS/model offset
    ok = bad = 0
    status = []
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(seg.row,))
        img = scenes.render(plant, cam, pose, seed=k)
        dets = scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=0.04, n_false=2, cam=cam)
        a = assoc.update(k, k / 15.0, dets, img, Pose(pose.r_world_from_cam, pose.position_m + gnss_offset_m))
        status.append(a.status)
        centres = tf.visible_px.mean(axis=1)
        for ad in a.detections:
            if ad.module_id is None:
                continue
            j = int(np.argmin(np.linalg.norm(centres - np.asarray(ad.detection.center_px), axis=1)))
            if plant.ids[tf.visible_idx[j]] == ad.module_id:
                ok += 1
            else:
                bad += 1
    print(f"\nassociation from gap {seg.anchor_benches}: {ok} correct, {bad} wrong ({ok / max(1, ok + bad):.4%})")
    assert status[0] == "initialised"  # the gap at the image centre initialises in the first frame
    assert "uninitialised" not in status and "lost" not in status
    assert ok > 4000
    assert ok / (ok + bad) >= 0.999


# --------------------------------------------------------------------------- CLI


def test_plan_cli_with_modules(tmp_path):
    f = tmp_path / "targets.txt"
    f.write_text("\n".join(TEN) + "\n")
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "inspector.cli", "plan", str(PPA2), "--modules", str(f), "--out", str(out),
                        "--no-png"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "full-row mission" in p.stdout and "bench_gap" in p.stdout
    r = read_reinspection(out / "plan.geojson")
    assert len(r.closeups) == 10
    bad = tmp_path / "bad.txt"
    bad.write_text("1-3-0-3\n9-9-9-9\n")
    p2 = subprocess.run([sys.executable, "-m", "inspector.cli", "plan", str(PPA2), "--modules", str(bad), "--out",
                         str(out), "--no-png"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p2.returncode == 1 and "line 2: module '9-9-9-9' is not in plant" in p2.stderr and "Traceback" not in p2.stderr

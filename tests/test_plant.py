"""Plant model: GeoJSON validation (each error names feature and field), save/load round trip,
structure queries against the layout's known geometry, frustum query, the committed plants."""

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from inspector.camera import CameraModel
from inspector.errors import PlantFileError
from inspector.plant import LayoutSpec, generate_layout, load_plant, plant_to_geojson, save_plant
from inspector.types import Pose

MISSIONS = Path(__file__).resolve().parents[1] / "missions"
ORIGIN = (14.4, 50.1, 300.0)
W, H, G, GAP = 0.992, 1.956, 0.02, 1.2  # portrait module width along the bench, height along slope


@pytest.fixture(scope="module")
def small():
    """2 rows x (3, 2 columns) benches x 2 lines, flat, facing south, tilt 25 deg."""
    spec = LayoutSpec(benches_cols=((3, 2), (3, 2)), lines_per_bench=2, module_gap_m=G, bench_gap_m=GAP,
                      row_pitch_m=7.0, tilt_deg=25.0, azimuth_deg=180.0)
    return generate_layout(spec, "small", ORIGIN)


@pytest.fixture()
def doc(small):
    return copy.deepcopy(plant_to_geojson(small))


def _load(tmp_path, doc_or_text):
    p = tmp_path / "plant.geojson"
    p.write_text(doc_or_text if isinstance(doc_or_text, str) else json.dumps(doc_or_text))
    return load_plant(p)


# --------------------------------------------------------------------------- validation


def test_missing_field_names_feature_and_field(tmp_path, doc):
    del doc["features"][3]["properties"]["tilt_deg"]
    mid = doc["features"][3]["properties"]["id"]
    with pytest.raises(PlantFileError, match=rf"plant.geojson: feature 3 \(id {mid}\): properties.tilt_deg is missing"):
        _load(tmp_path, doc)


def test_wrong_type_names_feature_field_and_value(tmp_path, doc):
    doc["features"][2]["properties"]["width_m"] = "abc"
    with pytest.raises(PlantFileError, match=r"feature 2 .*properties.width_m = 'abc' is not a number"):
        _load(tmp_path, doc)
    doc["features"][2]["properties"]["width_m"] = W
    doc["features"][2]["properties"]["row"] = True
    with pytest.raises(PlantFileError, match=r"feature 2 .*properties.row = True is not a non-negative integer"):
        _load(tmp_path, doc)


def test_non_rectangular_polygon(tmp_path, doc):
    ring = doc["features"][5]["geometry"]["coordinates"][0]
    ring[2][0] += 5e-6  # move the BR corner ~0.36 m east
    with pytest.raises(PlantFileError, match=r"feature 5 \(id [0-9-]+\): geometry is not a 0.992 x 1.956 m rectangle"):
        _load(tmp_path, doc)


def test_duplicate_id(tmp_path, doc):
    doc["features"][1]["properties"] = copy.deepcopy(doc["features"][0]["properties"])
    mid = doc["features"][0]["properties"]["id"]
    with pytest.raises(PlantFileError, match=rf"feature 1 \(id {mid}\): duplicate id '{mid}' \(also feature 0\)"):
        _load(tmp_path, doc)


def test_bad_id(tmp_path, doc):
    doc["features"][4]["properties"]["id"] = "0-0-9-9"
    with pytest.raises(PlantFileError, match=r"feature 4 \(id 0-0-9-9\): properties.id = '0-0-9-9' does not match"):
        _load(tmp_path, doc)


def test_ring_not_closed(tmp_path, doc):
    ring = doc["features"][6]["geometry"]["coordinates"][0]
    ring[4] = list(ring[1])
    with pytest.raises(PlantFileError, match=r"feature 6 .*geometry.coordinates\[0\] is not closed"):
        _load(tmp_path, doc)


def test_not_a_polygon(tmp_path, doc):
    doc["features"][0]["geometry"] = {"type": "Point", "coordinates": [14.4, 50.1, 300.0]}
    with pytest.raises(PlantFileError, match=r"feature 0 .*geometry must be a Polygon"):
        _load(tmp_path, doc)


@pytest.mark.parametrize("text, message", [
    ("", "file is empty"),
    ("   \n", "file is empty"),
    ("{not json", "not valid JSON"),
    ("[1, 2, 3]", "not a GeoJSON FeatureCollection"),
    ('{"type": "Topology", "objects": {}}', "not a GeoJSON FeatureCollection \\(type = 'Topology'\\)"),
    ('{"type": "FeatureCollection", "features": []}', "top-level 'plant' object"),
    ('{"type": "FeatureCollection", "plant": {"name": "x", "origin": [14, 50, 0]}, "features": []}',
     "no modules"),
])
def test_not_a_plant_file(tmp_path, text, message):
    with pytest.raises(PlantFileError, match=message) as e:
        _load(tmp_path, text)
    assert str(tmp_path / "plant.geojson") in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(PlantFileError, match="nope.geojson: file not found"):
        load_plant(tmp_path / "nope.geojson")


# --------------------------------------------------------------------------- round trip


def test_save_load_round_trip(tmp_path, small):
    p = tmp_path / "rt.geojson"
    save_plant(small, p)
    back = load_plant(p)
    assert back.ids == small.ids and back.name == "small"
    assert np.abs(back.corners_m - small.corners_m).max() < 2e-4  # 1e-9 deg and 0.1 mm rounding
    assert [m.type for m in back.modules] == [m.type for m in small.modules]
    assert np.allclose([m.tilt_deg for m in back.modules], 25.0, atol=1e-3)
    assert np.allclose([m.azimuth_deg for m in back.modules], 180.0, atol=1e-3)


def test_ring_order_is_tl_tr_br_bl_clockwise_from_above_for_south_facing(small):
    m = small.module("0-0-0-0")
    tl, tr, br, bl = m.corners_m
    assert tr[0] > tl[0]  # columns increase eastwards when seen from the south
    assert tl[2] > bl[2]  # top is the raised edge
    assert tl[1] > bl[1]  # the top edge is further north (back)
    xy = m.corners_m[:, :2]
    signed_area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    assert signed_area < 0  # clockwise
    assert np.allclose(m.normal, [0.0, -np.sin(np.radians(25)), np.cos(np.radians(25))], atol=1e-9)


# --------------------------------------------------------------------------- structure


def test_bench_gaps_count_and_positions(small):
    gaps = small.bench_gaps(0)
    assert len(gaps) == 1 and len(small.bench_gaps()) == 2
    g = gaps[0]
    assert (g.row, g.bench_a, g.bench_b) == (0, 0, 1)
    assert g.width_m == pytest.approx(GAP, abs=1e-9)
    b0 = small.bench(0, 0)
    len0 = 3 * W + 2 * G
    # midway between the facing bench ends, at mid-height of the bench
    expect_x = b0.corners_m[0, 0] + len0 + GAP / 2
    assert g.center_m[0] == pytest.approx(expect_x, abs=1e-9)
    assert g.center_m[2] == pytest.approx(b0.center_m[2], abs=1e-9)


def test_bench_end_modules(small):
    first, last = small.bench_end_modules(1)
    assert sorted(small.ids[i] for i in first) == ["1-0-0-0", "1-0-1-0"]
    assert sorted(small.ids[i] for i in last) == ["1-1-0-1", "1-1-1-1"]


def test_neighbours(small):
    assert sorted(small.neighbours("0-0-0-0")) == ["0-0-0-1", "0-0-1-0"]
    assert sorted(small.neighbours("0-0-1-1")) == ["0-0-0-1", "0-0-1-0", "0-0-1-2"]
    # benches are separate structures: no neighbour across a bench gap
    assert "0-1-0-0" not in small.neighbours("0-0-0-2")


def test_rows_axes_and_bounds(small):
    assert small.row_ids() == [0, 1]
    assert np.allclose(small.row_axis(0), [1, 0, 0], atol=1e-9)
    lo, hi = small.bounds_m()
    row_len = 5 * W + 3 * G + GAP
    assert hi[0] - lo[0] == pytest.approx(row_len, abs=1e-9)


def test_frustum_query_matches_hand_projection(small):
    """A nadir pinhole over the plant: u = cx + fx (E - E0) / (Z0 - Z), v = cy - fy (N - N0) / (Z0 - Z)."""
    cam = CameraModel(640, 480, 400.0, 400.0, 319.5, 239.5)
    c = np.array([2.0, 4.0, 12.0])
    r = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]).T  # columns: right=E, down=-N, forward=-U
    got = set(small.modules_in_frustum(cam, Pose(r, c)).tolist())
    corners = small.corners_m
    depth = c[2] - corners[..., 2]
    u = cam.cx + cam.fx * (corners[..., 0] - c[0]) / depth
    v = cam.cy - cam.fy * (corners[..., 1] - c[1]) / depth
    inside = ((u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)).all(axis=1)
    expect = set(np.flatnonzero(inside).tolist())
    assert 0 < len(expect) < len(small)  # a partial view, so the test discriminates
    assert got == expect
    # a margin just larger than the closest module's distance to the border removes that module
    border = np.minimum.reduce([u, cam.width - 1 - u, v, cam.height - 1 - v]).min(axis=1)
    margin = float(border[inside].min()) + 0.5
    expect_m = set(np.flatnonzero(inside & (border >= margin)).tolist())
    assert expect_m < expect
    assert set(small.modules_in_frustum(cam, Pose(r, c), margin_px=margin).tolist()) == expect_m
    # looking up into the sky sees nothing
    assert small.modules_in_frustum(cam, Pose(-r, c)).size == 0


# --------------------------------------------------------------------------- the committed plants


def _structure(plant, row):
    bs = plant.benches(row)
    return [b.n_cols for b in bs], {b.n_lines for b in bs}, len(plant.row_modules(row))


def test_committed_plants_match_the_paper_datasets():
    ppa1 = load_plant(MISSIONS / "ppa1.geojson")
    assert _structure(ppa1, 1) == ([26, 26, 25], {2}, 154)
    assert ppa1.row_ids() == [0, 1, 2]  # neighbouring rows in front and behind
    ppa2 = load_plant(MISSIONS / "ppa2.geojson")
    cols, lines, n = _structure(ppa2, 1)
    assert (len(cols), lines, n) == (10, {2}, 462)
    assert {ppa2.modules[i].type for i in ppa2.row_modules(1)} == {"light", "dark"}
    ppb = load_plant(MISSIONS / "ppb.geojson")
    assert _structure(ppb, 1) == ([35, 35], {5}, 350)
    m = ppb.module("1-0-0-0")
    assert (m.width_m, m.height_m) == (1.956, 0.992)  # landscape
    m = ppa1.module("1-0-0-0")
    assert (m.width_m, m.height_m) == (0.992, 1.956)  # portrait
    for p in (ppa1, ppa2, ppb):
        gaps = [g.width_m for g in p.bench_gaps()]
        assert all(1.0 <= w <= 1.5 for w in gaps)
        assert p.info.origin_lat_deg == pytest.approx(50.1, abs=0.1)


def test_plant_a_full_size():
    # its load time (< 0.2 s target) is measured by `make bench` (bench/bench_plant.py), not asserted
    # here: a timed test fails on a loaded machine (1.3 s under load average 6) without a defect
    p = load_plant(MISSIONS / "plant_a_full.geojson")
    assert len(p) == 4974
    lo, hi = p.bounds_m()
    assert hi[0] - lo[0] == pytest.approx(275, rel=0.05)
    assert hi[1] - lo[1] == pytest.approx(140, rel=0.05)
    assert 2.0 < hi[2] - lo[2] < 6.0  # terrain variation plus the bench height
    assert 290 < p.info.origin_h_m < 320


def test_generator_reproduces_the_committed_files():
    r = subprocess.run([sys.executable, str(MISSIONS / "make_plants.py"), "--check"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr

"""Mission config: strict loading (unknown key, wrong type, out of range -> ConfigError naming the
file, dotted key and value), paper defaults, the ready missions, dumping, the key reference."""

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

from inspector.camera import h20t_wide_1080p
from inspector.config import (MissionConfig, iter_keys, load_dataclass, load_mission, markdown_reference,
                              mission_from_dict, mission_to_toml, opt)
from inspector.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "missions"


def write(tmp_path, body, name="m.toml"):
    p = tmp_path / name
    p.write_text('[mission]\nplant = "plant.geojson"\n' + body)
    return p


def error_of(tmp_path, body):
    p = write(tmp_path, body)
    with pytest.raises(ConfigError) as e:
        load_mission(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: "), msg  # every message names the file first
    return msg.removeprefix(f"{p}: ")


def test_minimal_mission_gets_the_paper_defaults(tmp_path):
    cfg = load_mission(write(tmp_path, ""))
    assert cfg.mission.plant == (tmp_path / "plant.geojson").resolve()
    assert cfg.name == "m" and cfg.mission.coverage_threshold == 0.99 and cfg.mission.camera == "rgb"
    d = cfg.detector
    assert (d.unet_input_width, d.unet_threshold, d.yolo_input, d.yolo_score) == (480, 0.8, 640, 0.8)
    assert (d.edge_max_dim_px, d.preseg_input) == (800, (400, 225))
    s = cfg.structure
    assert (s.max_overlap, s.size_percentile, s.ransac_residual_frac, s.gap_th) == (0.2, 75.0, 0.2, 0.1)
    assert cfg.tracking.alpha == 0.8
    loc = cfg.localization
    assert (loc.filter, loc.sigma, loc.th_d_m, loc.th_r_factor) == ("paper", 0.16, 10.0, 2.0)
    p = cfg.planner
    assert (p.max_view_angle_deg, p.standoff_min_m, p.standoff_max_m, p.max_move_per_frame_m) == (30.0, 10.0, 30.0, 0.33)
    assert cfg.guidance.setpoint_rate_hz == 20.0 and cfg.output.runs_dir == Path("runs")
    assert cfg.mission.time.utcoffset() is not None and 8 <= cfg.mission.time.hour <= 11


@pytest.mark.parametrize("body, expect", [
    ("[camera]\nfsp = 3\n", "camera.fsp = 3: unknown key (did you mean camera.fps?)"),
    ("[sim.model_offset]\nyaw = 1\n", "sim.model_offset.yaw = 1: unknown key (did you mean sim.model_offset.yaw_deg?)"),
    ("[cameras]\nfps = 3\n", "cameras = {fps = 3}: unknown key (did you mean camera?)"),
    ("[mission.extra]\nx = 1\n", "mission.extra = {x = 1}: unknown key"),
])
def test_unknown_keys_are_rejected_with_their_dotted_path(tmp_path, body, expect):
    assert error_of(tmp_path, body).startswith(expect)


@pytest.mark.parametrize("body, expect", [
    ("[camera]\nfps = true\n", 'camera.fps = true: must be a number'),
    ("[camera]\nfps = \"30\"\n", 'camera.fps = "30": must be a number'),
    ("[sim]\nseed = true\n", "sim.seed = true: must be an integer"),
    ("[sim]\nseed = 1.5\n", "sim.seed = 1.5: must be an integer"),
    ("[detector]\npreseg = 1\n", "detector.preseg = 1: must be a boolean (true or false)"),
    ("[detector]\nmethod = \"rcnn\"\n", 'detector.method = "rcnn": must be one of "unet", "yolo", "edge"'),
    ("[detector]\nunet_input_width = [480]\n", 'detector.unet_input_width = [480]: must be an integer or one of "auto"'),
    ("[detector]\nunet_input_width = 480.0\n", 'detector.unet_input_width = 480.0: must be an integer or one of "auto"'),
    ("rows = [1, \"2\"]\n", 'mission.rows[1] = "2": must be an integer'),
    ("time = \"tomorrow\"\n", 'mission.time = "tomorrow": is not an ISO 8601 date-time'),
    ("time = 2026-06-21T10:00:00\n", "mission.time = 2026-06-21T10:00:00: needs a UTC offset"),
    ("[camera]\ndist = [0.1, 0, 0, 0]\n", "camera.dist = [0.1, 0, 0, 0]: must be a list of 5 values (got 4)"),
    ("[sim]\nmodel_offset = 3\n", "sim.model_offset = 3: must be a table"),
])
def test_wrong_types_are_rejected(tmp_path, body, expect):
    assert error_of(tmp_path, body).startswith(expect)


@pytest.mark.parametrize("body, expect", [
    ("[camera]\nfps = -3\n", "camera.fps = -3: must be > 0"),
    ("[detector]\nunet_threshold = 1.5\n", "detector.unet_threshold = 1.5: must be <= 1"),
    ("coverage_threshold = -0.1\n", "mission.coverage_threshold = -0.1: must be >= 0"),
    ("rows = [0, -1]\n", "mission.rows[1] = -1: must be >= 0"),
    ("[detector]\nunet_input_width = 488\n", 'detector.unet_input_width = 488: must be a multiple of 16 in [160, 1920] or "auto"'),
    ("[detector]\nunet_input_width = 1936\n", 'detector.unet_input_width = 1936: must be a multiple of 16 in [160, 1920] or "auto"'),
    ("[planner]\nmax_view_angle_deg = 90\n", "planner.max_view_angle_deg = 90: must be < 90"),
    ("[camera]\nfps = nan\n", "camera.fps = nan: must be finite"),
    # cross-field rules
    ("[camera]\nfps = 10\nprocessing_fps = 15\n", "camera.processing_fps = 15.0: exceeds camera.fps = 10"),
    ("[camera]\nprocessing_fps = 3\n[planner]\nmax_speed_m_s = 1.5\n",
     "planner.max_speed_m_s = 1.5: exceeds planner.max_move_per_frame_m * camera.processing_fps = 0.33 * 3"),
    ("[planner]\nstandoff_m = 40\n", "planner.standoff_m = 40.0: outside [standoff_min_m, standoff_max_m] = [10, 30]"),
    ("[planner]\ngeofence_polygon = [[14.4, 50.1], [14.5, 50.1]]\n",
     "planner.geofence_polygon = [[14.4, 50.1], [14.5, 50.1]]: needs at least 3 vertices"),
    ("[detector]\nyolo_input = 650\n", "detector.yolo_input = 650: must be a multiple of 32"),
    ("rows = [1, 1]\n", "mission.rows = [1, 1]: lists a row twice"),
    ("[safety]\nbattery_rtl_pct = 10\nbattery_land_pct = 15\n", "safety.battery_land_pct = 15.0: exceeds battery_rtl_pct = 10"),
    ("[safety]\nvision_loss_action = \"land\"\n", 'safety.vision_loss_action = "land": must be one of "hold_then_gnss", "rtl"'),
])
def test_out_of_range_values_are_rejected(tmp_path, body, expect):
    assert error_of(tmp_path, body).startswith(expect)


def test_int_is_accepted_for_float_and_typed_as_float(tmp_path):
    cfg = load_mission(write(tmp_path, "[camera]\nfps = 25\nprocessing_fps = 5\n"))
    assert cfg.camera.fps == 25.0 and isinstance(cfg.camera.fps, float)


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match=r"nope.toml: file not found"):
        load_mission(tmp_path / "nope.toml")
    p = tmp_path / "broken.toml"
    p.write_text("[mission\nplant = 1\n")
    with pytest.raises(ConfigError, match=r"broken.toml: not valid TOML \(.*line 1"):
        load_mission(p)
    p.write_text("[camera]\nfps = 30\n")
    with pytest.raises(ConfigError, match=r"broken.toml: mission is missing"):
        load_mission(p)
    p.write_text("[mission]\nname = \"x\"\n")
    with pytest.raises(ConfigError, match=r"broken.toml: mission.plant is missing"):
        load_mission(p)


def test_time_as_string_with_offset_and_absolute_plant(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text(f'[mission]\nplant = "{tmp_path / "x" / "p.geojson"}"\ntime = "2026-03-01T07:30:00Z"\nname = "spring"\n')
    cfg = load_mission(p)
    assert cfg.mission.time.isoformat() == "2026-03-01T07:30:00+00:00"
    assert cfg.mission.plant == tmp_path / "x" / "p.geojson" and cfg.name == "spring"


def test_camera_models(tmp_path):
    cfg = load_mission(write(tmp_path, ""))
    assert cfg.camera.camera_model() == h20t_wide_1080p()
    small = load_mission(write(tmp_path, "[camera]\nwidth = 960\nheight = 540\n")).camera.camera_model()
    assert (small.width, small.height) == (960, 540)
    assert small.fx == pytest.approx(h20t_wide_1080p().fx / 2)
    cam = load_mission(write(tmp_path, '[camera]\nmodel = "explicit"\nwidth = 640\nheight = 512\n'
                                       'fx = 1000\nfy = 1001\ndist = [-0.1, 0.01, 0, 0, 0]\n')).camera.camera_model()
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.dist[0]) == (1000.0, 1001.0, 319.5, 255.5, -0.1)
    msg = error_of(tmp_path, '[camera]\nmodel = "explicit"\nwidth = 640\nheight = 512\n')
    assert msg.startswith('camera.fx = 0.0: must be > 0 with model = "explicit"')


@pytest.mark.parametrize("name, standoff_m, speed_m_s, fps", [
    ("ppa1", 12.0, 0.8, 3.0), ("ppa2", 23.0, 3.8, 15.0), ("ppb", 14.0, 1.8, 6.0), ("plant_a_full", 12.0, 0.8, 3.0),
])
def test_ready_missions_load_with_the_paper_settings(name, standoff_m, speed_m_s, fps):
    cfg = load_mission(MISSIONS / f"{name}.toml")
    assert cfg.name == name
    assert cfg.mission.plant == (MISSIONS / f"{name}.geojson").resolve() and cfg.mission.plant.is_file()
    assert (cfg.planner.standoff_m, cfg.planner.max_speed_m_s, cfg.camera.processing_fps) == (standoff_m, speed_m_s, fps)
    assert cfg.planner.max_speed_m_s / cfg.camera.processing_fps <= 0.33


def test_dump_round_trip(tmp_path):
    cfg = load_mission(MISSIONS / "ppa2.toml")
    text = mission_to_toml(cfg)
    again = mission_from_dict(tomllib.loads(text), MISSIONS / "ppa2.toml")
    assert again == cfg
    # and the dump of a changed value is read back changed (the comparison is not vacuous)
    changed = mission_from_dict(tomllib.loads(text.replace("sigma = 0.16", "sigma = 0.2")), MISSIONS / "ppa2.toml")
    assert changed.localization.sigma == 0.2 and changed != cfg


def test_every_key_is_documented_and_the_reference_is_current():
    keys = list(iter_keys(MissionConfig))
    assert len(keys) > 60
    undocumented = [k for k, _, _, meta, _ in keys if not meta.get("doc")]
    assert not undocumented
    assert (ROOT / "docs" / "config.md").read_text() == markdown_reference(), \
        "docs/config.md is stale: python -m inspector.config > docs/config.md"


# --------------------------------------------------------------------------- the generic loader


@dataclass(frozen=True, slots=True)
class Inner:
    k: float = opt(1.0, "k", gt=0.0, lt=2.0)


@dataclass(frozen=True, slots=True)
class Outer:
    name: str = opt(doc="required")
    size: int | None = opt(None, "optional", min=1)
    pts: tuple[tuple[float, float], ...] = opt((), "points")
    inner: Inner = opt(doc="nested", factory=Inner)


def test_generic_loader_on_another_dataclass():
    o = load_dataclass(Outer, {"name": "a", "size": 3, "pts": [[1, 2], [3.5, 4]], "inner": {"k": 1.5}}, "x.toml")
    assert o == Outer("a", 3, ((1.0, 2.0), (3.5, 4.0)), Inner(1.5))
    assert load_dataclass(Outer, {"name": "b"}) == Outer("b")
    with pytest.raises(ConfigError, match=r"^x.toml: inner.k = 2: must be < 2$"):
        load_dataclass(Outer, {"name": "a", "inner": {"k": 2}}, "x.toml")
    with pytest.raises(ConfigError, match=r"^x.toml: sec.size = 0: must be >= 1$"):
        load_dataclass(Outer, {"name": "a", "size": 0}, "x.toml", prefix="sec")
    with pytest.raises(ConfigError, match=r"^x.toml: pts\[1\]\[0\] = \"a\": must be a number$"):
        load_dataclass(Outer, {"name": "a", "pts": [[1, 2], ["a", 4]]}, "x.toml")
    with pytest.raises(ConfigError, match=r"^x.toml: name is missing$"):
        load_dataclass(Outer, {}, "x.toml")
    o = load_dataclass(Outer, {"name": "a"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.name = "b"  # type: ignore[misc]


def test_readme_summarises_every_key():
    readme = (ROOT / "README.md").read_text()
    lines = readme.splitlines()
    for key, *_ in iter_keys(MissionConfig):
        section, short = key.split(".", 1)
        row = next((ln for ln in lines if ln.startswith(f"| `[{section}]` |")), None)
        assert row is not None, f"README has no row for [{section}]"
        assert f"`{short}`" in row, f"README does not mention {key}"

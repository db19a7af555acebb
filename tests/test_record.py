"""Flight folder writer/reader: round trip, interpolation with yaw wrap, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from inspector.camera import h20t_wide_1080p, look_at
from inspector.errors import FlightFolderError
from inspector.plant import LayoutSpec, generate_layout
from inspector.record import FlightFolderWriter, GapRow, TelemetrySample, read_flight


def _sample(t, yaw, lat=50.0):
    return TelemetrySample(t, lat, 14.0, 300.0, 0.5, 0.1, 0.0, 1.0, -2.0, yaw, 0.0, -40.0, yaw)


@pytest.fixture()
def flight_dir(tmp_path):
    plant = generate_layout(LayoutSpec(benches_cols=((3, 3),)), "rec", (14.0, 50.0, 300.0))
    d = tmp_path / "f"
    with FlightFolderWriter(d) as w:
        w.write_meta("rec", "sim", 3.0, inspected_row=0, notes="test", extra_key="kept", seed=7)
        w.write_camera(h20t_wide_1080p())
        w.write_plant(plant)
        for k in range(3):
            w.add_frame(k, k / 3.0, np.full((54, 96, 3), 40 * k, np.uint8))
            pose = look_at((k, -10.0, 8.0), (k, 0.0, 1.0))
            w.add_truth_pose(k, k / 3.0, pose)
            w.add_visible(k, ["0-0-0-0", "0-0-0-1"], np.arange(16, dtype=float).reshape(2, 4, 2) + k)
            w.add_gaps(k, [GapRow(0, 0, 1, 100.0 + k, 200.0)])
        for i, (t, yaw) in enumerate([(0.0, 350.0), (0.1, 356.0), (0.2, 2.0), (0.3, 8.0)]):
            w.add_telemetry(_sample(t, yaw))
        w.write_truth_file("offset.json", "{}")
    return d


def test_round_trip(flight_dir):
    f = read_flight(flight_dir)
    assert f.meta["extra_key"] == "kept" and f.fps == 3.0 and f.inspected_row == 0 and f.name == "rec"
    assert f.camera == h20t_wide_1080p()
    assert f.plant_path.exists()
    assert f.frames.frame.tolist() == [0, 1, 2]
    np.testing.assert_allclose(f.frames.t_s, [0, 1 / 3, 2 / 3], atol=1e-6)
    assert f.frames.file[1] == "frames/000001.jpg"
    img = f.load_frame(2)
    assert img.shape == (54, 96, 3) and abs(float(img.mean()) - 80) < 2
    assert len(f.telemetry) == 4
    pose = f.truth.pose(1)
    ref = look_at((1, -10.0, 8.0), (1, 0.0, 1.0))
    np.testing.assert_allclose(pose.position_m, ref.position_m, atol=1e-6)
    np.testing.assert_allclose(pose.r_world_from_cam, ref.r_world_from_cam, atol=1e-7)
    ids, corners = f.truth.visible_in(2)
    assert ids == ("0-0-0-0", "0-0-0-1")
    np.testing.assert_allclose(corners, np.arange(16).reshape(2, 4, 2) + 2, atol=1e-3)
    assert f.truth.gaps_in(1) == (GapRow(0, 0, 1, 101.0, 200.0),)
    assert f.truth.gaps_in(99) == ()


def test_telemetry_interpolation_handles_yaw_wrap(flight_dir):
    f = read_flight(flight_dir)
    s = f.telemetry_at(0.15)  # between 356 and 2 deg: the short way is 359
    assert s.yaw_deg == pytest.approx(359.0, abs=1e-6)
    assert s.gimbal_yaw_deg == pytest.approx(359.0, abs=1e-6)
    assert f.telemetry_at(0.25).yaw_deg == pytest.approx(5.0, abs=1e-6)
    assert f.telemetry_at(-1.0).yaw_deg == pytest.approx(350.0)  # clamped
    assert s.lat_deg == pytest.approx(50.0) and s.gimbal_pitch_deg == pytest.approx(-40.0)


def test_missing_and_malformed_content_is_named(flight_dir):
    tel = flight_dir / "telemetry.csv"
    lines = tel.read_text().splitlines()
    parts = lines[2].split(",")
    parts[3] = "abc"
    lines[2] = ",".join(parts)
    tel.write_text("\n".join(lines) + "\n")
    with pytest.raises(FlightFolderError, match=r"telemetry.csv: line 3, column 4 \(alt_m\): 'abc' is not a finite number"):
        read_flight(flight_dir)


def test_missing_file_and_column(flight_dir):
    (flight_dir / "camera.json").unlink()
    with pytest.raises(FlightFolderError, match="camera.json: file not found"):
        read_flight(flight_dir)


def test_missing_column(flight_dir):
    fr = flight_dir / "frames.csv"
    fr.write_text(fr.read_text().replace("frame,t_s,file", "frame,time,file"))
    with pytest.raises(FlightFolderError, match=r"frames.csv: line 1: missing column\(s\) t_s"):
        read_flight(flight_dir)


def test_bad_toml_and_fps(flight_dir):
    m = flight_dir / "flight.toml"
    m.write_text(m.read_text().replace("fps = 3.0", "fps = -1"))
    with pytest.raises(FlightFolderError, match="flight.toml: fps = -1 must be a number > 0"):
        read_flight(flight_dir)
    m.write_text("name = ")
    with pytest.raises(FlightFolderError, match="flight.toml: not valid TOML"):
        read_flight(flight_dir)


def test_unknown_files_and_columns_ignored_empty_gnss_is_nan(flight_dir):
    (flight_dir / "truth" / "something_new.bin").write_bytes(b"\x00\x01")
    tel = flight_dir / "telemetry.csv"
    lines = tel.read_text().splitlines()
    lines[0] += ",battery_v"
    lines[1:] = [l + ",15.1" for l in lines[1:]]
    p = lines[2].split(",")
    p[1] = p[2] = p[3] = ""  # a GNSS dropout
    lines[2] = ",".join(p)
    tel.write_text("\n".join(lines) + "\n")
    f = read_flight(flight_dir)
    assert np.isnan(f.telemetry["lat_deg"][1]) and np.isfinite(f.telemetry["lat_deg"][2])
    assert f.telemetry_at(0.1).lat_deg == pytest.approx(50.0)


def test_time_going_backwards(flight_dir):
    fr = flight_dir / "frames.csv"
    lines = fr.read_text().splitlines()
    lines[3] = lines[3].replace("0.666667", "0.100000")
    fr.write_text("\n".join(lines) + "\n")
    with pytest.raises(FlightFolderError, match=r"frames.csv: line 4, column 2 \(t_s\): time goes backwards"):
        read_flight(flight_dir)


def test_writer_refuses_non_empty_folder(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "precious.txt").write_text("keep")
    with pytest.raises(FlightFolderError, match="not empty"):
        FlightFolderWriter(tmp_path / "x")
    with pytest.raises(FlightFolderError, match="not a flight folder"):
        FlightFolderWriter(tmp_path / "x", overwrite=True)
    assert (tmp_path / "x" / "precious.txt").exists()


def test_not_a_folder(tmp_path):
    with pytest.raises(FlightFolderError, match="flight folder not found"):
        read_flight(tmp_path / "nope")

"""Radiometric thermal streams of `inspector fly` (inspector/frames.py): 16-bit frames from a
capture or a folder, pairing with the RGB stream by capture time, the thermal stream as the camera,
and the fly command's camera options checked before anything is opened."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from inspector.errors import CameraError, ConfigError
from inspector.frames import (FolderRadiometricSource, Frame, PairedSource, RadiometricSource, ThermalPrimarySource,
                              radiometric_dn)
from inspector.thermal import celsius_from_dn, dn_from_celsius, thermal_view


def test_radiometric_dn_takes_uint16_and_y16_bytes():
    dn = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000 + 29315)
    assert radiometric_dn(dn, "x") is dn
    assert np.array_equal(radiometric_dn(dn[:, :, None], "x"), dn)
    y16 = dn.astype("<u2").view(np.uint8).reshape(3, 4, 2)  # what a Y16 capture gives as 2 channels
    assert np.array_equal(radiometric_dn(y16, "x"), dn)
    flat = dn.astype("<u2").view(np.uint8).reshape(1, -1)  # V4L2 without conversion: one row of bytes
    assert np.array_equal(radiometric_dn(flat, "x", (3, 4)), dn)
    with pytest.raises(CameraError, match=r"--thermal 'cam0': frame of shape \(3, 4, 3\) and dtype uint8"):
        radiometric_dn(np.zeros((3, 4, 3), np.uint8), "--thermal 'cam0'")  # an 8-bit colour stream
    with pytest.raises(CameraError, match="not a 16-bit radiometric frame"):
        radiometric_dn(flat, "x")  # flat bytes need the frame size


def _write_frames(folder: Path, temps_c) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k, t in enumerate(temps_c):
        dn = dn_from_celsius(np.full((6, 8), t, float))
        dn[2:4, 3:5] = dn_from_celsius(t + 10.0)  # a hot spot
        assert cv2.imwrite(str(folder / f"{k:04d}.png"), dn)
        out.append(dn)
    return out


def _frames_of(src, n: int, timeout_s: float = 5.0) -> list[Frame]:
    got, last, t0 = [], -1, time.monotonic()
    while len(got) < n and time.monotonic() - t0 < timeout_s:
        f = src.latest(last)
        if f is not None:
            got.append(f)
            last = f.index
        time.sleep(0.002)
    return got


def test_thermal_folder_as_the_camera_gives_the_view_and_the_radiometric_frame(tmp_path):
    dns = _write_frames(tmp_path / "th", [20.0, 25.0, 30.0])
    src = ThermalPrimarySource(FolderRadiometricSource(tmp_path / "th", rate_hz=20.0), "white_hot")
    assert src.provides_thermal and src.primary == "thermal"
    src.start()
    try:
        got = _frames_of(src, 3)
    finally:
        src.stop()
    assert len(got) == 3, src.error
    for f, dn in zip(got, dns):
        assert np.array_equal(f.thermal_dn, dn) and f.thermal_t_s == f.t_s
        assert f.image.shape == (6, 8, 3) and f.image.dtype == np.uint8
        assert np.array_equal(f.image, thermal_view(celsius_from_dn(dn), None, "white_hot"))
        assert f.image[2, 3, 0] > f.image[0, 0, 0]  # white-hot: the hot spot is brighter
    assert abs(float(celsius_from_dn(got[1].thermal_dn[0, 0])) - 25.0) < 0.006
    assert 0.03 < got[2].t_s - got[0].t_s < 0.3  # played at 20 Hz


def test_thermal_folder_errors_name_the_folder_and_the_file(tmp_path):
    with pytest.raises(CameraError, match="no .tif/.tiff/.png radiometric frames"):
        FolderRadiometricSource(tmp_path, 5.0)
    (tmp_path / "0000.png").write_bytes(cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes())
    src = FolderRadiometricSource(tmp_path, 50.0)
    src.start()
    src._thread.join(2.0)
    assert src.error is not None and "0000.png" in src.error and "not a 16-bit radiometric frame" in src.error


class _Rgb:
    """RGB frames at given capture times (what `latest` of a started source would hand out)."""

    def __init__(self, times_s):
        self.frames = [Frame(k, t, np.full((2, 2, 3), k, np.uint8)) for k, t in enumerate(times_s)]
        self.error = None

    def latest(self, after_index: int = -1):
        nxt = [f for f in self.frames if f.index > after_index]
        return nxt[0] if nxt else None


def _thermal_with(times_s) -> RadiometricSource:
    th = RadiometricSource("thermal-test", keep=16)
    for k, t in enumerate(times_s):
        dn = np.full((2, 3), 29315 + k, np.uint16)
        th._recent.append(Frame(k, t, dn, None, dn, t))
    return th


def test_paired_source_attaches_the_nearest_thermal_frame_within_the_skew():
    rgb = _Rgb([10.00, 10.20, 10.40, 10.60])
    th = _thermal_with([9.98, 10.11, 10.24, 10.37])  # 8 Hz beside 5 Hz RGB, the last one 0.23 s before 10.60
    src = PairedSource(rgb, th, max_skew_s=0.1)
    out = [src._capture() for _ in range(4)]
    # (image, truth, t_s, thermal_dn, thermal_t_s)
    assert [o[2] for o in out] == [10.00, 10.20, 10.40, 10.60]
    assert out[0][4] == 9.98 and int(out[0][3][0, 0]) == 29315
    assert out[1][4] == 10.24 and int(out[1][3][0, 0]) == 29317  # 0.04 s away, nearer than 10.11
    assert out[2][4] == 10.37
    assert out[3][3] is None and np.isnan(out[3][4])  # 0.23 s > 0.1 s: no thermal frame attached
    assert (src.n_paired, src.n_unpaired) == (3, 1)
    assert src.provides_thermal and src.primary == "rgb"
    with pytest.raises(CameraError, match="max_skew_s"):
        PairedSource(rgb, th, max_skew_s=0.0)


def test_paired_source_reports_a_thermal_stream_error():
    th = _thermal_with([1.0])
    th._error = "CameraError: --thermal '0': frame of shape (4, 4, 3) and dtype uint8 is not ..."
    src = PairedSource(_Rgb([1.0]), th)
    assert src.error.startswith("thermal: CameraError: --thermal '0'")


def _fly_args(*argv) -> argparse.Namespace:
    from inspector.commands.fly import configure

    p = argparse.ArgumentParser()
    configure(p)
    return p.parse_args(["m.toml", *argv])


def test_fly_camera_options_are_checked_against_the_mission_camera(tmp_path):
    from inspector.commands.fly import thermal_options, thermal_size
    from inspector.thermal import ThermalRig, h20t_rig, h20t_thermal_640

    with pytest.raises(ConfigError, match="--thermal '0': mission.camera = 'rgb' uses no thermal camera"):
        thermal_options(_fly_args("--camera", "1", "--thermal", "0"), "rgb")
    with pytest.raises(ConfigError, match="--camera is required"):
        thermal_options(_fly_args(), "rgb")
    with pytest.raises(ConfigError, match="--camera is required"):
        thermal_options(_fly_args("--thermal", "0"), "both")  # both needs the RGB stream too
    with pytest.raises(ConfigError, match="with --camera sim: the sim camera renders the thermal camera"):
        thermal_options(_fly_args("--camera", "sim", "--thermal", "0"), "both")
    with pytest.raises(ConfigError, match="mission.camera = 'both': give the radiometric stream with --thermal"):
        thermal_options(_fly_args("--camera", "rtsp://gimbal/wide"), "both")
    with pytest.raises(ConfigError, match="--max-thermal-skew-s"):
        thermal_options(_fly_args("--camera", "sim", "--max-thermal-skew-s", "0"), "both")
    assert thermal_options(_fly_args("--camera", "sim"), "rgb") == (None, None)
    cam, rig = thermal_options(_fly_args("--thermal", "0"), "thermal")  # thermal alone: no --camera needed
    assert cam == h20t_thermal_640() and rig.to_json_dict() == h20t_rig().to_json_dict()
    # a calibrated rig and camera, as a run folder writes them
    mine = ThermalRig.from_angles((0.5, -0.2, 0.1))
    mine.save(tmp_path / "rig.json")
    h20t_thermal_640().save(tmp_path / "cam.json")
    cam, rig = thermal_options(_fly_args("--camera", "sim", "--thermal-rig", str(tmp_path / "rig.json"),
                                         "--thermal-camera", str(tmp_path / "cam.json")), "both")
    assert rig.to_json_dict() == mine.to_json_dict() and cam == h20t_thermal_640()
    assert thermal_size("640x512") == (512, 640) and thermal_size(None) is None
    with pytest.raises(ConfigError, match="--thermal-size '640': expected WxH"):
        thermal_size("640")


def test_fly_sim_camera_renders_the_thermal_frame_for_a_both_mission(tmp_path):
    """`inspector fly --camera sim` composes the same simulated camera as `inspector sim`
    (`sitl.compose.make_sim_camera`): for mission.camera = "both" every frame carries the
    radiometric frame of its trigger, and the controller's thermal check accepts the source."""
    from inspector.config import load_mission
    from inspector.mission.controller import MissionRun, check_thermal_source
    from inspector.plant import load_plant
    from sitl.camera import CameraState
    from sitl.compose import make_sim_camera, make_world, sim_thermal_camera
    from tests.mission_helpers import short_mission
    from tests.test_mission_thermal import _States

    cfg = load_mission(short_mission(tmp_path / "m", mission_extra='camera = "both"'))
    world = make_world(load_plant(cfg.mission.plant), cfg)
    tworld, rig, tcam = sim_thermal_camera(world, cfg, [0])
    row = world.truth.benches(0)[0].corners_m.mean(axis=0)
    p = row + 15.0 * world.truth.row_normal(0) + np.array([0.0, 0.0, 8.0])
    lon, lat, alt = world.truth.frame.to_geodetic(p)
    fwd = row - p
    yaw = float(np.degrees(np.arctan2(fwd[0], fwd[1])))
    pitch = float(np.degrees(np.arcsin(fwd[2] / np.linalg.norm(fwd))))
    st = CameraState(float(lat), float(lon), float(alt), np.zeros(3), yaw, pitch, 0.0, 0.0)
    cam = cfg.camera.camera_model()
    src = make_sim_camera(world, cam, _States(st), cfg, 10.0, tworld, rig, tcam, "rgb")
    mr = MissionRun(cfg, None, None, cam, None, "edge", src, tmp_path, thermal_rig=rig, thermal_cam=tcam)
    assert check_thermal_source(mr) is True
    src.start()
    try:
        got = _frames_of(src, 1, timeout_s=20.0)
    finally:
        src.stop()
    assert got, src.error
    f = got[0]
    assert f.image.shape == (cam.height, cam.width, 3)
    assert f.thermal_dn.shape == (tcam.height, tcam.width) and f.thermal_dn.dtype == np.uint16
    t_c = celsius_from_dn(f.thermal_dn)
    assert 0.0 < float(np.median(t_c)) < 80.0 and float(t_c.max()) > float(t_c.min()) + 5.0  # a real scene

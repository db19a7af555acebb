"""The `inspector` console script: dispatch, the one InspectorError handler, exit codes, and
`inspector check` through the real entry point (subprocess)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from inspector import cli

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "missions"
CONSOLE = Path(sys.executable).parent / "inspector"

FAKE = '''
from inspector.errors import ConfigError

def configure(parser):
    parser.add_argument("what")

def run(args):
    if args.what == "config":
        raise ConfigError("x.toml: camera.fps = -3: must be > 0")
    if args.what == "ctrl-c":
        raise KeyboardInterrupt
    if args.what == "torch":
        import h1_surely_not_installed_module  # noqa: F401
    print("ran", args.what, args.verbose)
    return 0
'''


@pytest.fixture()
def fake_command(tmp_path, monkeypatch):
    (tmp_path / "h1_fake_command.py").write_text(FAKE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(cli.COMMANDS, "fake", ("h1_fake_command", "a test command"))
    monkeypatch.setitem(cli.COMMANDS, "later", ("inspector.commands._h1_not_written_yet", "comes later"))


def test_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("plan", "sim", "fly", "replay", "eval", "dataset", "export", "check", "train", "compare"):
        assert f"\n    {name} " in out
    assert cli.main(["--version"]) == 0


def test_missing_module_is_listed_and_says_not_available(fake_command, capsys):
    assert cli.main(["--help"]) == 0
    assert "comes later [not available yet]" in capsys.readouterr().out
    assert cli.main(["later", "--any", "args"]) == 2
    assert "inspector later: not available yet" in capsys.readouterr().err


def test_dispatch_and_verbose_flag(fake_command, capsys):
    assert cli.main(["fake", "hello"]) == 0
    assert capsys.readouterr().out.strip() == "ran hello False"
    assert cli.main(["-v", "fake", "hi"]) == 0
    assert capsys.readouterr().out.strip() == "ran hi True"
    assert cli.main(["fake", "hi", "--verbose"]) == 0
    assert capsys.readouterr().out.strip() == "ran hi True"


def test_inspector_error_is_one_line_without_traceback(fake_command, capsys):
    assert cli.main(["fake", "config"]) == 1
    err = capsys.readouterr().err
    assert err == "error: x.toml: camera.fps = -3: must be > 0\n"


def test_ctrl_c_exits_130(fake_command, capsys):
    assert cli.main(["fake", "ctrl-c"]) == 130


def test_missing_optional_dependency_is_one_line(fake_command, capsys):
    assert cli.main(["fake", "torch"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: Python module 'h1_surely_not_installed_module' is not installed")
    assert "Traceback" not in err


def test_usage_errors_exit_2(fake_command, capsys):
    assert cli.main(["fake"]) == 2  # missing positional
    assert cli.main(["no-such-command"]) == 2
    assert cli.main([]) == 2
    assert "usage: inspector" in capsys.readouterr().err


def _run(*args, cwd=ROOT):
    return subprocess.run([str(CONSOLE), *map(str, args)], capture_output=True, text=True, timeout=120, cwd=cwd)


def test_check_ready_mission_through_console_script():
    assert CONSOLE.exists(), f"console script missing: {CONSOLE} (pip install -e .)"
    r = _run("check", MISSIONS / "ppa1.toml")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "154 modules" in r.stdout and "mission ok" in r.stdout
    assert "Traceback" not in r.stderr


def test_check_broken_mission_file_exits_1_with_clear_message(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((MISSIONS / "ppa1.toml").read_text().replace("processing_fps = 3", "processing_fps = 3\nfsp = 30")
                   .replace('plant = "ppa1.geojson"', f'plant = "{MISSIONS / "ppa1.geojson"}"'))
    r = _run("check", bad)
    assert r.returncode == 1
    assert r.stderr.strip() == f"error: {bad}: camera.fsp = 30: unknown key (did you mean camera.fps?)"


def test_check_broken_plant_file_names_feature_and_field(tmp_path):
    doc = json.loads((MISSIONS / "ppa1.geojson").read_text())
    del doc["features"][7]["properties"]["height_m"]
    (tmp_path / "plant.geojson").write_text(json.dumps(doc))
    (tmp_path / "m.toml").write_text('[mission]\nplant = "plant.geojson"\nrows = [1]\n')
    r = _run("check", tmp_path / "m.toml")
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    assert "feature 7 (id 0-0-0-7): properties.height_m is missing" in r.stderr
    assert r.stderr.startswith("error: ")


def test_check_row_not_in_plant_and_sun_down(tmp_path):
    (tmp_path / "m.toml").write_text(f'[mission]\nplant = "{MISSIONS / "ppa1.geojson"}"\nrows = [7]\n'
                                     'time = 2026-12-21T03:00:00+01:00\n')
    r = _run("check", tmp_path / "m.toml")
    assert r.returncode == 1
    assert "mission.rows = [7]: row(s) [7] not in the plant" in r.stderr
    assert "the sun is down" in r.stderr


def test_bench_runner_writes_machine_info_and_merges(tmp_path):
    out = tmp_path / "results.json"
    cmd = [sys.executable, "-m", "bench.run", "--out", str(out)]
    r = subprocess.run(cmd + ["--only", "plant_a_full_frustum"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    m = doc["machine"]
    assert m["cpu_count"] >= 1 and m["python"] == ".".join(map(str, sys.version_info[:3]))
    assert m["numpy"] and m["timestamp"].endswith("+00:00")
    res = doc["benchmarks"]["plant_a_full_frustum"]["results"]
    assert res["modules"] == 4974 and 0 < res["visible"] < 4974 and res["median_ms"] > 0
    doc["benchmarks"]["kept_from_before"] = {"module": "x", "results": {}}
    out.write_text(json.dumps(doc))
    r = subprocess.run(cmd + ["--only", "plant_a_full_frustum"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and "kept_from_before" in json.loads(out.read_text())["benchmarks"]
    r = subprocess.run(cmd + ["--only", "no_such_bench"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "no such benchmark" in r.stderr


def test_check_verifies_weights_sha256(tmp_path):
    import hashlib

    wdir = tmp_path / "w"
    wdir.mkdir()
    blob = b"not really onnx, but bytes with a known digest"
    (wdir / "unet.onnx").write_bytes(blob)
    digest = hashlib.sha256(blob).hexdigest()
    (wdir / "manifest.toml").write_text(
        f'[models.unet]\nfile = "unet.onnx"\nsha256 = "{digest}"\nkind = "unet"\ninput_width = 480\ninput_height = 272\n')
    mission = tmp_path / "m.toml"
    mission.write_text(f'[mission]\nplant = "{MISSIONS / "ppa1.geojson"}"\nrows = [1]\n[detector]\nweights_dir = "w"\n')
    r = _run("check", mission)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "sha256 " + digest[:12] in r.stdout
    # yolo is not in the manifest
    mission.write_text(mission.read_text() + 'method = "yolo"\n')
    r = _run("check", mission)
    assert r.returncode == 1 and "needs model 'yolo', not in the manifest (have: unet)" in r.stderr
    # a corrupted file is named
    mission.write_text(mission.read_text().replace('method = "yolo"\n', ""))
    (wdir / "unet.onnx").write_bytes(blob + b"!")
    r = _run("check", mission)
    assert r.returncode == 1 and str(wdir / "unet.onnx") in r.stderr and "sha256" in r.stderr
    assert "Traceback" not in r.stderr

"""Short missions for the flight tests: one bench of a few columns with neighbouring rows.

Frames are rendered at 960x540 (the H20T lens scaled) so a whole closed-loop flight --
take-off, GNSS transit, anchor confirmation, one bench, RTL, landing -- takes about a minute
of wall time on a 2-core machine.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from inspector.plant import LayoutSpec, generate_layout, save_plant

REPO = Path(__file__).resolve().parents[1]


def short_mission(folder: Path, cols: int = 12, extra: str = "", seed: int = 1, mission_extra: str = "") -> Path:
    """Write short.geojson (3 rows of one bench, row 1 inspected) and short.toml; return the TOML.

    extra : TOML appended at the end (whole sections); mission_extra : lines added to [mission]
    (e.g. 'camera = "both"')
    """
    folder.mkdir(parents=True, exist_ok=True)
    spec = LayoutSpec(benches_cols=((cols,), (cols,), (cols,)), lines_per_bench=2, orientation="portrait",
                      row_pitch_m=7.5, first_row_origin_m=(-cols / 2.0, -7.5, 0.0))
    save_plant(generate_layout(spec, "short", (14.4012, 50.1034, 300.0)), folder / "short.geojson")
    toml = folder / "short.toml"
    toml.write_text(f"""[mission]
name = "short"
plant = "short.geojson"
time = 2026-06-21T10:00:00+02:00
rows = [1]
coverage_threshold = 0.99
{mission_extra}

[camera]
width = 960
height = 540
fps = 30
processing_fps = 3

[detector]
method = "edge"

[planner]
standoff_m = 12.0
max_speed_m_s = 0.8
geofence_radius_m = 150

[sim]
seed = {seed}
{extra}
""")
    return toml


def run_sim(mission: Path, out: Path, *args: str, timeout_s: float = 400.0) -> tuple[int, dict, str]:
    """`inspector sim MISSION --headless --out OUT ARGS` as a process: (exit code, summary, output)."""
    cmd = [sys.executable, "-m", "inspector.cli", "sim", str(mission), "--headless", "--out", str(out), *args]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
    s = out / "summary.json"
    summary = json.loads(s.read_text()) if s.exists() else {}
    return p.returncode, summary, p.stdout + p.stderr


RUN_FOLDER_FILES = ("config.toml", "run.json", "events.log", "telemetry.csv", "detections.jsonl", "poses.csv",
                    "plan.geojson", "plant.geojson", "patches.csv", "coverage.geojson", "summary.json", "report.md",
                    "report.png", "flight/flight.toml", "flight/frames.csv", "flight/telemetry.csv",
                    "flight/truth/poses.csv", "flight/truth/visible.csv", "truth/offset.json")


def missing_files(run: Path) -> list[str]:
    return [f for f in RUN_FOLDER_FILES if not (run / f).exists()]


def uncovered_modules(run: Path) -> list[tuple[str, str]]:
    """(module id, coverage status) of the inspected modules without a valid patch: what a coverage
    assertion prints, so a failure in CI names the modules (row end? one column?) and not just a ratio."""
    p = run / "coverage.geojson"
    if not p.exists():
        return [("?", "no coverage.geojson")]
    feats = json.loads(p.read_text()).get("features", [])
    return [(f["properties"].get("id", "?"), f["properties"].get("status", "?")) for f in feats
            if f["properties"].get("status") != "ok"]


def coverage_failure(run: Path, summary: dict) -> str:
    """The message of a failed coverage assertion: summary figures, uncovered modules, event tail."""
    keys = ("modules_total", "modules_with_valid_patch", "modules_with_verified_patch", "modules_with_wrong_patch",
            "processing_fps", "detector_ms_median", "association_id_accuracy", "outcome")
    ev = (run / "events.log").read_text()[-2500:] if (run / "events.log").exists() else ""
    return (f"{ {k: summary.get(k) for k in keys} }\nuncovered: {uncovered_modules(run)}\nevents:\n{ev}")

"""`inspector plan` through the console entry point, as a subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from inspector.mission.plan_io import read_plan

ROOT = Path(__file__).resolve().parents[1]
PPA1 = ROOT / "missions" / "ppa1.toml"
pytestmark = pytest.mark.skipif(not PPA1.exists(), reason="missions/ppa1.toml is not in the repository yet")


def inspector(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "inspector.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def test_plan_ppa1_at_ten_in_the_morning(tmp_path):
    out = tmp_path / "out"
    p = inspector("plan", str(PPA1), "--time", "2026-06-21T10:00:00+02:00", "--out", str(out), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert (out / "plan.png").stat().st_size > 10_000
    plan = read_plan(out / "plan.geojson")
    assert plan.ok and [r.row for r in plan.rows] == [1]  # ppa1.toml inspects row 1
    rp = plan.rows[0]
    assert rp.standoff_m == pytest.approx(12.0) and rp.speed_m_s == pytest.approx(0.8)  # from ppa1.toml
    assert rp.view_angle_deg <= 30.0 and rp.glare_margin_deg >= 10.0 and rp.shadow_margin_deg >= 5.0
    for word in ("row", "side", "standoff", "pitch", "speed", "view", "glare", "shadow", "duration"):
        assert word in p.stdout
    doc = json.loads((out / "plan.geojson").read_text())
    assert doc["plan"]["mission"] == "ppa1" and doc["plan"]["time"] == "2026-06-21T10:00:00+02:00"


def test_plan_before_dawn_is_refused_with_the_reason(tmp_path):
    p = inspector("plan", str(PPA1), "--time", "2026-06-21T03:00:00+02:00", "--out", str(tmp_path), cwd=tmp_path)
    assert p.returncode != 0
    assert "row 1: the Sun is below the horizon" in p.stderr
    assert "nearest valid window 2026-06-21 0" in p.stderr
    assert "Traceback" not in p.stderr
    assert not read_plan(tmp_path / "plan.geojson").ok  # the refused plan is still written


def test_plan_rejects_a_time_without_offset(tmp_path):
    p = inspector("plan", str(PPA1), "--time", "2026-06-21T10:00:00", "--out", str(tmp_path), cwd=tmp_path)
    assert p.returncode != 0 and "no UTC offset" in p.stderr

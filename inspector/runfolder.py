"""The run folder (`runs/<utc>-<name>/`, DESIGN.md "Outputs of a run") and its writers.

Everything is written as it happens and flushed, so a crash or a Ctrl-C loses nothing:
events.log, telemetry.csv, detections.jsonl and poses.csv are append-only line files.
Replay, sim and fly all write the same files, so any run can be scored by `inspector eval`.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import subprocess
from pathlib import Path
from typing import Iterable

import numpy as np

from inspector.types import Detections, Pose

POSES_FIELDS = ["frame", "t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "source", "eps_r_px", "n_points"]
TELEMETRY_FIELDS = ["t_s", "lat_deg", "lon_deg", "alt_m", "vn_m_s", "ve_m_s", "vd_m_s", "roll_deg", "pitch_deg",
                    "yaw_deg", "gimbal_roll_deg", "gimbal_pitch_deg", "gimbal_yaw_deg"]


def git_revision(repo_dir: Path | None = None) -> str:
    """Current commit (with '-dirty' when the tree has changes), or 'unknown' outside git."""
    cwd = repo_dir or Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def new_run_dir(runs_dir: Path, name: str, out: Path | None = None) -> Path:
    """`out` if given, else runs_dir/<UTC timestamp>-<name>; created, never reused."""
    if out is not None:
        path = Path(out)
    else:
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        path = Path(runs_dir) / f"{stamp}-{name}"
        k = 1
        while path.exists():
            path = Path(runs_dir) / f"{stamp}-{name}-{k}"
            k += 1
    path.mkdir(parents=True, exist_ok=True)
    return path


def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if np.isnan(v) else f"{v:.6f}".rstrip("0").rstrip(".") if abs(v) < 1e6 else f"{v:.3f}"
    return str(v)


class _LineCsv:
    def __init__(self, path: Path, fields: list[str]) -> None:
        self._f = open(path, "w", newline="")
        self._w = csv.writer(self._f)
        self._w.writerow(fields)
        self._f.flush()

    def row(self, values: Iterable) -> None:
        self._w.writerow([_fmt(v) for v in values])
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


class RunWriter:
    """Append-only writers of one run folder. Use as a context manager."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._events = open(self.path / "events.log", "a")
        self._det = open(self.path / "detections.jsonl", "w")
        self._poses = _LineCsv(self.path / "poses.csv", POSES_FIELDS)
        self._tel = _LineCsv(self.path / "telemetry.csv", TELEMETRY_FIELDS)

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ one-off files
    def write_json(self, name: str, obj) -> None:
        (self.path / name).write_text(json.dumps(obj, indent=2, default=str))

    def write_text(self, name: str, text: str) -> None:
        (self.path / name).write_text(text)

    def write_meta(self, config_toml: str, weights_sha256: dict[str, str], extra: dict | None = None) -> None:
        """Resolved config, git revision, weights hashes."""
        self.write_text("config.toml", config_toml)
        meta = {"git_revision": git_revision(), "weights_sha256": weights_sha256,
                "created_utc": dt.datetime.now(dt.timezone.utc).isoformat()}
        meta.update(extra or {})
        self.write_json("run.json", meta)

    # ------------------------------------------------------------------ streams
    def event(self, t_s: float, text: str) -> None:
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%H:%M:%S.%f")[:-3]
        self._events.write(f"{stamp} t={t_s:9.3f} {text}\n")
        self._events.flush()

    def telemetry(self, t_s: float, lat_deg: float, lon_deg: float, alt_m: float, v_ned_m_s, rpy_deg, gimbal_rpy_deg) -> None:
        self._tel.row([t_s, lat_deg, lon_deg, alt_m, *v_ned_m_s, *rpy_deg, *gimbal_rpy_deg])

    def detections(self, frame: int, t_s: float, dets: Detections, module_ids: list[str | None] | None = None,
                   track_ids: list[int | None] | None = None, gaps: list[dict] | None = None,
                   bench_end: bool = False, extra: dict | None = None) -> None:
        """One detections.jsonl line (DESIGN.md schema)."""
        mods = []
        for k, d in enumerate(dets.modules):
            mods.append({"corners_px": np.round(np.asarray(d.corners_px, float), 2).tolist(),
                         "module_id": None if module_ids is None else module_ids[k],
                         "track_id": None if track_ids is None else track_ids[k],
                         "score": round(float(d.score), 4)})
        line = {"frame": frame, "t_s": round(t_s, 4), "modules": mods, "gaps": gaps or [], "bench_end": bool(bench_end)}
        if dets.timings_ms:
            line["timings_ms"] = {k: round(float(v), 3) for k, v in dets.timings_ms.items()}
        if extra:
            line.update(extra)
        self._det.write(json.dumps(line) + "\n")
        self._det.flush()

    def pose(self, frame: int, t_s: float, pose: Pose | None, source: str, eps_r_px: float = float("nan"),
             n_points: int = 0) -> None:
        if pose is None:
            return
        q = pose.q_wxyz
        self._poses.row([frame, t_s, *[float(x) for x in pose.position_m], *[float(x) for x in q], source,
                         float(eps_r_px), int(n_points)])

    def close(self) -> None:
        for f in (self._events, self._det):
            if not f.closed:
                f.close()
        self._poses.close()
        self._tel.close()

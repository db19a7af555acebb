"""Benchmark: the full per-frame pipeline at 1920x1080 on the U-Net path (issue 6).

    .venv/bin/python -m bench.bench_pipeline [--frames 40]

A fresh rendered ``ppa1`` replica (sitl, seed 4243, the first `frames` frames at 3 fps) is
replayed frame by frame through the production pipeline (`inspector.replay.ReplayPipeline`
with the default config sections): detector -> structure -> anchors -> tracking ->
association -> PnP + filter (`Localizer`). Frames are decoded before the clock starts.

Detectors: ``unet`` when weights/manifest.toml lists a verifying U-Net (2 onnxruntime
threads; ``unet_1thread`` the same with 1 thread: onnxruntime's idle worker spins and competes
with the CV stages on a 2-core machine), else it is reported as ``{"available": false,
"reason": "no weights yet: ..."}``; and ``truth`` (the flight's truth quads as detections:
the pipeline without the CNN), always.

Reported per detector: median and p95 of every stage [ms, wall] (the detector's own
``pre``/``infer``/``post`` as ``det_pre`` ...) and of the frame total, both wall-clock and CPU
time (``time.process_time``: all threads of the process, so with 2 onnxruntime threads CPU can
exceed wall), the ratio of the medians to the 33.3 ms camera frame period, and the load
average (the machine is shared). Targets (issue 6): U-Net path <= 20 ms median and <= 35 ms
p95 (paper: 52 ms on a 4-core i7).

Before/after in one run (the machine's load changes by the minute, so compare only numbers
taken side by side)::

    .venv/bin/python -m bench.bench_pipeline --frames 40 --compare a3561cc --reps 3

renders the flight once, extracts the given git revision (``git archive``) into a temporary
folder and alternates this tree and that one (each rep a fresh process, U-Net path),
reporting per stage the median over every timed frame of all reps, and the ratio new / old.
``--flight DIR`` reuses a rendered flight folder instead of rendering one.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

FRAME_PERIOD_MS = 1000.0 / 30.0
TARGETS = {"median_ms": 20.0, "p95_ms": 35.0}


def _stats(values: list[float]) -> dict:
    a = np.asarray(values, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"median_ms": None, "p95_ms": None}
    return {"median_ms": round(float(np.median(a)), 3), "p95_ms": round(float(np.percentile(a, 95)), 3)}


def _flight(tmp: str, frames: int):
    from sitl.dataset import make_flight

    return make_flight("ppa1", f"{tmp}/ppa1", seed=4243, frames=frames, progress=False)


def _replay(folder, detector: str, threads: int = 2, warmup: int = 3) -> dict:
    """Time `ReplayPipeline.process` on every frame of `folder` with `detector`."""
    from inspector.geo import ned_to_enu
    from inspector.plant import load_plant
    from inspector.record import read_flight
    from inspector.replay import (ReplayOptions, ReplayPipeline, _config_sections, build_detector,
                                  flight_direction, weights_available)

    if detector in ("unet", "yolo"):
        ok, info = weights_available(detector)
        if not ok:
            return {"available": False, "reason": f"no weights yet: {info}"}
    flight = read_flight(folder, truth=False)
    plant = load_plant(flight.plant_path)
    row = flight.inspected_row
    vel = ned_to_enu(np.stack([flight.telemetry[c] for c in ("vn_m_s", "ve_m_s", "vd_m_s")], axis=1))
    direction = flight_direction(plant, row, vel)
    options = ReplayOptions(detector=detector, threads=threads)
    secs, _ = _config_sections(None)
    detect, _ = build_detector(options, folder, flight.camera, secs["detector"])
    pipe = ReplayPipeline(plant, flight.camera, row, direction, detect, options, secs)
    n = len(flight.frames)
    images = [flight.load_frame(i) for i in range(n)]
    tels = [flight.telemetry_at(float(flight.frames.t_s[i])) for i in range(n)]
    stages: dict[str, list[float]] = {}
    wall, cpu = [], []
    n_pnp = 0
    for i in range(n):
        frame, t_s = int(flight.frames.frame[i]), float(flight.frames.t_s[i])
        t0, c0 = time.perf_counter(), time.process_time()
        r = pipe.process(frame, t_s, images[i], tels[i])
        t1, c1 = time.perf_counter(), time.process_time()
        if i < warmup:  # first frames pay imports, session warm-up and caches
            continue
        wall.append((t1 - t0) * 1e3)
        cpu.append((c1 - c0) * 1e3)
        n_pnp += r.estimate.pose_pnp is not None
        det_ms = sum(float(v) for k, v in r.estimate.timings_ms.items()
                     if k.startswith("det_") and k != "det_total")
        det_ms = float(r.estimate.timings_ms.get("det_total", det_ms))
        stages.setdefault("detector", []).append(det_ms)
        for k, v in r.estimate.timings_ms.items():
            if k.startswith("det_") and k != "det_total":
                stages.setdefault(k, []).append(float(v))
        for k, v in r.timings_ms.items():
            stages.setdefault(k, []).append(float(v))
        for k in ("pnp", "filter"):
            if k in r.estimate.timings_ms:
                stages.setdefault(k, []).append(float(r.estimate.timings_ms[k]))
    tot_w, tot_c = _stats(wall), _stats(cpu)
    out = {"available": True, "frames_timed": len(wall), "pnp_valid_frames": n_pnp,
           "stages_wall": {k: _stats(v) for k, v in stages.items()},
           "total_wall": tot_w, "total_cpu": tot_c,
           "wall_median_over_frame_period": round(tot_w["median_ms"] / FRAME_PERIOD_MS, 3),
           "cpu_median_over_frame_period": round(tot_c["median_ms"] / FRAME_PERIOD_MS, 3),
           "onnx_threads": threads if detector in ("unet", "yolo") else 0}
    if detector == "unet":
        out["targets"] = TARGETS
        out["meets_targets_wall"] = bool(tot_w["median_ms"] <= TARGETS["median_ms"]
                                         and tot_w["p95_ms"] <= TARGETS["p95_ms"])
    return out


def pipeline_1080p(frames: int = 40) -> dict:
    """Per-frame pipeline timings at 1920x1080 for the U-Net path and the truth-quad path."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        folder = _flight(tmp, frames)
        load0 = os.getloadavg()[0]
        res = {"unet": _replay(folder, "unet"), "unet_1thread": _replay(folder, "unet", threads=1),
               "truth": _replay(folder, "truth")}
        res["load_avg_1min"] = [round(load0, 2), round(os.getloadavg()[0], 2)]
    res.update({"size": "1920x1080", "frame_period_ms": round(FRAME_PERIOD_MS, 2), "dataset": "ppa1 seed 4243",
                "frames": frames})
    return res


def _replay_in(tree: str, folder: str, detector: str = "unet") -> dict:
    """This file's `_replay` on the inspector package of source tree `tree`, in a fresh process
    (both sides of a comparison are timed by the same code)."""
    import subprocess
    import sys

    code = ("import importlib.util, json, sys; sys.path.insert(0, sys.argv[1]); "
            "spec = importlib.util.spec_from_file_location('bench_pipeline_any', sys.argv[4]); "
            "b = importlib.util.module_from_spec(spec); spec.loader.exec_module(b); "
            "r = b._replay(sys.argv[2], sys.argv[3]); print('@@' + json.dumps(r))")
    out = subprocess.run([sys.executable, "-c", code, tree, folder, detector, os.path.abspath(__file__)],
                         capture_output=True, text=True, check=True, cwd=tree)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("@@")][-1]
    return json.loads(line[2:])


def compare(rev: str, frames: int = 40, reps: int = 3, flight: str | None = None, detector: str = "unet") -> dict:
    """This tree against git revision `rev`, alternating, on the same flight (see the docstring).

    Per stage: the median of the per-rep medians [ms wall] for "new" (this tree) and "old"
    (`rev`), and new / old.
    """
    import subprocess
    import tempfile
    from pathlib import Path

    here = str(Path(__file__).resolve().parents[1])
    with tempfile.TemporaryDirectory() as tmp:
        old_tree = f"{tmp}/old"
        os.makedirs(old_tree)
        arch = subprocess.run(["git", "-C", here, "archive", rev], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", old_tree], input=arch, check=True)
        for extra in ("weights",):  # untracked large files the old tree needs, if any
            if not os.path.exists(f"{old_tree}/{extra}") and os.path.exists(f"{here}/{extra}"):
                os.symlink(f"{here}/{extra}", f"{old_tree}/{extra}")
        folder = flight or str(_flight(tmp, frames))
        load0 = os.getloadavg()[0]
        runs: dict[str, list[dict]] = {"new": [], "old": []}
        for _ in range(reps):
            runs["new"].append(_replay_in(here, folder, detector))
            runs["old"].append(_replay_in(old_tree, folder, detector))
        load1 = os.getloadavg()[0]
    out: dict = {"rev": rev, "reps": reps, "frames": frames, "detector": detector,
                 "load_avg_1min": [round(load0, 2), round(load1, 2)]}
    for key in ("median_ms", "p95_ms"):
        table: dict[str, dict] = {}
        stage_names = list(runs["new"][0]["stages_wall"]) + ["total_wall", "total_cpu"]
        for st in stage_names:
            row = {}
            for side in ("new", "old"):
                vals = []
                for r in runs[side]:
                    v = r["stages_wall"].get(st) if st in r["stages_wall"] else r.get(st)
                    if v is not None and v.get(key) is not None:
                        vals.append(v[key])
                row[side] = round(float(np.median(vals)), 3) if vals else None
            if row["new"] is not None and row["old"]:
                row["new_over_old"] = round(row["new"] / row["old"], 3)
            table[st] = row
        out["stages_" + key.replace("_ms", "") + "_ms"] = table
    tot = out["stages_median_ms"]["total_wall"]
    out["frame_period_ms"] = round(FRAME_PERIOD_MS, 2)
    out["wall_median_over_frame_period"] = {k: round(tot[k] / FRAME_PERIOD_MS, 3) for k in ("new", "old")
                                            if tot.get(k) is not None}
    return out


BENCHMARKS = {"pipeline_1080p": pipeline_1080p}

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--compare", metavar="REV", help="alternate this tree with git revision REV")
    ap.add_argument("--reps", type=int, default=3, help="runs per tree with --compare")
    ap.add_argument("--flight", help="rendered flight folder to reuse (with --compare)")
    a = ap.parse_args()
    if a.compare:
        print(json.dumps(compare(a.compare, a.frames, a.reps, a.flight), indent=2))
    else:
        print(json.dumps(pipeline_1080p(a.frames), indent=2))

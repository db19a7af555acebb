"""Embedded vehicle simulator: real-time factor and telemetry rates (while the renderer runs).

    python -m bench.bench_sim          # prints the JSON

- `sim_physics_rtf`: autopilot + dynamics stepping in-process at 100 Hz (no I/O): simulated
  seconds per CPU second on one core.
- `sim_process_rates`: the simulator process at --speed 1 for 6 s while this process renders
  1920x1080 frames continuously (the simulated camera's load); MAVLink message rates seen by a
  listener on the MAVSDK port, truth-channel rate, and the process's own real-time capacity
  (simulated seconds per busy wall second; > 1 means it keeps up with real time on one core).
"""

from __future__ import annotations

import collections
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def sim_physics_rtf(sim_s: float = 60.0) -> dict:
    from sitl.autopilot import Autopilot
    from sitl.dynamics import Setpoint

    ap = Autopilot(seed=1)
    ap.set_param("MIS_TAKEOFF_ALT", 10.0)
    ap.arm()
    ap.takeoff()
    dt = 0.01
    c0, t0 = time.process_time(), time.perf_counter()
    n = int(sim_s / dt)
    for i in range(n):
        if i % 5 == 0:
            ap.offboard_setpoint(Setpoint(velocity_m_s=(2.0, 0.0, 0.0), position_m=(float("nan"),) * 2 + (-10.0,)))
        if i == 2000:
            ap.set_mode((6, 0))
        ap.step(dt)
    cpu = time.process_time() - c0
    wall = time.perf_counter() - t0
    return {"sim_s": sim_s, "rate_hz": 100, "cpu_s": round(cpu, 3), "rtf_cpu": round(sim_s / cpu, 1),
            "rtf_wall": round(sim_s / wall, 1), "step_us": round(1e6 * cpu / n, 1)}


def sim_process_rates(duration_s: float = 6.0, render: bool = True) -> dict:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from sitl.truth_channel import TruthReceiver

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        port = s.getsockname()[1]
    listener = mavutil.mavlink_connection(f"udpin:0.0.0.0:{port}", source_system=245, source_component=190)
    stop = threading.Event()
    frames = [0]

    def renderer():
        import cv2

        from bench.bench_render import _scene
        cv2.setNumThreads(1)
        ren, traj = _scene()
        t = 20.0
        while not stop.is_set():
            ren.render(traj.state(t).pose)
            frames[0] += 1
            t += 0.1

    with TruthReceiver(0) as rx, tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "stats.json"
        th = threading.Thread(target=renderer, daemon=True) if render else None
        if th:
            th.start()
            time.sleep(2.0)         # scene built, renderer busy
        f0 = frames[0]
        proc = subprocess.Popen([sys.executable, "-m", "sitl.vehicle", "--home", "49.1951,16.6068,250",
                                 "--connect", f"127.0.0.1:{port}", "--truth-port", str(rx.port),
                                 "--duration", str(duration_s + 1.0), "--stats-file", str(stats_path)],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        counts: collections.Counter = collections.Counter()
        t_first = None
        n_truth0 = None
        n_truth_end = None
        deadline = time.monotonic() + duration_s + 10.0
        while time.monotonic() < deadline:
            msg = listener.recv_match(blocking=True, timeout=0.5)
            if msg is None:
                if proc.poll() is not None:
                    break
                continue
            now = time.monotonic()
            if t_first is None:
                t_first, n_truth0 = now, rx.n_received
            if now - t_first <= duration_s:
                counts[(msg.get_srcComponent(), msg.get_type())] += 1
            else:
                if n_truth_end is None:
                    n_truth_end = rx.n_received
                if proc.poll() is not None:
                    break
        n_truth = (n_truth_end if n_truth_end is not None else rx.n_received) - (n_truth0 or 0)
        proc.wait(timeout=20)
        stop.set()
        rendered = frames[0] - f0
        if th:
            th.join(timeout=10)
        stats = json.loads(stats_path.read_text())
    listener.close()
    rates = {f"{'gimbal.' if c == 154 else ''}{t}": round(n / duration_s, 1) for (c, t), n in sorted(counts.items())}
    return {"duration_s": duration_s, "renderer_running": render,
            "renderer_fps_meanwhile": round(rendered / (duration_s + 1.0), 1) if render else None,
            "mavlink_hz": rates, "truth_hz": round(n_truth / duration_s, 1),
            "process_real_time_capacity": stats["real_time_factor_capacity"],
            "process_sim_s": stats["sim_s"], "process_wall_s": stats["wall_s"]}


BENCHMARKS = {"sim_physics_rtf": sim_physics_rtf, "sim_process_rates": sim_process_rates}

if __name__ == "__main__":
    print(json.dumps({k: f() for k, f in BENCHMARKS.items()}, indent=1))

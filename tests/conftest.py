"""Shared fixtures: flight backends (embedded simulator process, real PX4 SITL process).

Every backend gets fresh ports (and, for PX4, a fresh work dir and instance number), so
flight tests are independent and may run in parallel. Nothing here mocks MAVSDK: tests
talk to a real process over UDP.
"""

from __future__ import annotations

import os
import random
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HOME = (49.1951, 16.6068, 250.0)        # lat, lon, alt of the test home


def free_udp_port() -> int:
    """A UDP port nobody is bound to right now (bind to 0 and release)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        return s.getsockname()[1]


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
            return True
        except OSError:
            return False


@dataclass
class Backend:
    """A running flight backend that MAVSDK reaches at `url`."""

    name: str                        # "embedded" | "px4"
    url: str                         # MAVSDK connection URL (udpin://0.0.0.0:PORT)
    port: int
    sysid: int
    speed: float                     # simulated seconds per wall second
    truth_port: int | None = None
    control_port: int | None = None
    proc: subprocess.Popen | None = None
    px4: object | None = None
    extra: dict = field(default_factory=dict)

    def wall(self, sim_s: float) -> float:
        """Wall seconds for `sim_s` simulated seconds."""
        return sim_s / self.speed

    def send_fault(self, line: str, timeout_s: float = 2.0) -> str:
        """Embedded only: send a fault line on the control channel; returns the reply."""
        assert self.control_port, "no control channel on this backend"
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout_s)
            s.sendto(line.encode(), ("127.0.0.1", self.control_port))
            return s.recv(1024).decode()


def start_embedded(tmp_path: Path, speed: float = 2.0, extra_args: tuple[str, ...] = ()) -> Backend:
    port, truth, ctl = free_udp_port(), free_udp_port(), free_udp_port()
    stats = tmp_path / "sim_stats.json"
    cmd = [sys.executable, "-m", "sitl.vehicle", "--home", ",".join(map(str, HOME)),
           "--connect", f"127.0.0.1:{port}", "--speed", str(speed), "--truth-port", str(truth),
           "--control-port", str(ctl), "--stats-file", str(stats), *extra_args]
    log = open(tmp_path / "sim.log", "w")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 20.0
    while "ready" not in (tmp_path / "sim.log").read_text():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"simulator did not start: {(tmp_path / 'sim.log').read_text()[-2000:]}")
        time.sleep(0.05)
    b = Backend("embedded", f"udpin://0.0.0.0:{port}", port, 1, speed, truth, ctl, proc)
    b.extra["stats"] = stats
    b.extra["log"] = tmp_path / "sim.log"
    return b


def stop_embedded(b: Backend) -> None:
    if b.proc and b.proc.poll() is None:
        b.proc.terminate()
        try:
            b.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            b.proc.kill()
            b.proc.wait(timeout=5)


def _pick_px4_instance() -> int:
    """An instance N whose PX4 ports are all free (PX4 binds 18570+N, 14580+N, ...).

    Only 0..9: PX4's rcS sends the onboard link to 14540+N for N <= 9 and to 14549 above."""
    cands = list(range(1, 10))
    random.shuffle(cands)
    for n in cands:
        ports = (14540 + n, 18570 + n, 14580 + n, 14280 + n, 13030 + n, 19450 + n)
        if all(_udp_free(p) for p in ports) and not Path(f"/tmp/px4_lock-{n}").exists():
            return n
    raise RuntimeError("no free PX4 SITL instance number")


def start_px4(tmp_path: Path) -> Backend:
    from sitl.px4 import Px4Home, Px4Sitl
    n = _pick_px4_instance()
    px4 = Px4Sitl(tmp_path / "px4", n, Px4Home(*HOME))
    px4.start()
    return Backend("px4", px4.mavsdk_url, 14540 + n, px4.sysid, 1.0, px4=px4)


@pytest.fixture(params=["embedded", pytest.param("px4", marks=[pytest.mark.px4, pytest.mark.slow])])
def flight_backend(request, tmp_path):
    """A fresh flight backend per test: the embedded simulator or real PX4 SITL."""
    if request.param == "px4":
        from sitl.px4 import px4_available
        ok, why = px4_available()
        if not ok:
            pytest.skip(why)
        b = start_px4(tmp_path)
        try:
            yield b
        finally:
            b.px4.stop()
            if os.environ.get("INSPECTOR_KEEP_PX4_LOGS") is None:
                b.px4.remove_workdir()
    else:
        b = start_embedded(tmp_path)
        try:
            yield b
        finally:
            stop_embedded(b)


@pytest.fixture
def embedded_sim(tmp_path):
    """The embedded simulator only (tests of simulator features PX4 has no equivalent for)."""
    b = start_embedded(tmp_path)
    try:
        yield b
    finally:
        stop_embedded(b)


def wait_until(pred, timeout_s: float, interval_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(interval_s)
    return pred()


# Files whose tests fly a whole mission on the embedded simulator in real time (app + simulator
# process + renderer), in two xdist groups of about 4.5 minutes each: with the PX4 SITL group that
# makes at most three flights at once (one flight uses 0.4-0.65 of a core: it waits on real time).
_MISSION_FLIGHT_GROUPS = {"test_mission_faults.py": "mission_a", "test_mission_sim.py": "mission_b",
                          "test_mission_thermal.py": "mission_b", "test_mission_reinspect.py": "mission_b"}


# modules with costly module-scoped fixtures (renders, replays, trained-model runs)
_MODULE_FIXTURE_FILES = ("test_matrix.py", "test_association.py", "test_unet.py", "test_replay.py",
                         "test_reinspection.py", "test_anchors.py", "test_render.py", "test_dataset.py",
                         "test_structure.py", "test_yolo.py", "test_world.py", "test_render_ground_skip.py",
                         "test_thermal_render.py")


def pytest_collection_modifyitems(config, items):
    """xdist groups (`make test` runs `-n 3 --dist loadgroup`): every PX4 SITL test on one worker
    (instance numbers are picked by probing ports, which two workers could race), the embedded
    mission flights in two groups (`_MISSION_FLIGHT_GROUPS`), each module with a costly module
    fixture on one worker; all other tests are spread over the workers."""
    for item in items:
        if item.get_closest_marker("px4") is not None:
            item.add_marker(pytest.mark.xdist_group("px4"))
        elif item.path.name in _MISSION_FLIGHT_GROUPS:
            item.add_marker(pytest.mark.xdist_group(_MISSION_FLIGHT_GROUPS[item.path.name]))
        elif item.path.name in _MODULE_FIXTURE_FILES:
            # one worker per module: split over both, each would build the module fixture (the
            # matrix's 20 s build ran twice)
            item.add_marker(pytest.mark.xdist_group(item.path.stem))

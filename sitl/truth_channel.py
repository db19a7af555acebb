"""Truth side channel: the simulator's TRUE state over localhost UDP.

Consumers: the simulated camera (renders the true world from the true pose) and
evaluation. Never the localizer: the application only sees MAVLink telemetry and frames.

Wire format (version 1): one UTF-8 JSON object per datagram, published every physics
step (100 Hz simulated time by default) to each ``--truth-port`` (default 14660)::

    {"v": 1, "seq": 123, "t_s": 12.34,                 # simulation time [s]
     "home_lat_deg": .., "home_lon_deg": .., "home_alt_m": ..,   # home (alt = ellipsoidal)
     "lat_deg": .., "lon_deg": .., "alt_m": ..,         # true vehicle position
     "enu_m": [e, n, u],                                # true position rel. home, ENU [m]
     "vel_enu_m_s": [ve, vn, vu],
     "q_enu_from_body_wxyz": [w, x, y, z],             # body FRD -> ENU
     "roll_deg": .., "pitch_deg": .., "yaw_deg": ..,    # aircraft Z-Y-X, yaw from north
     "gimbal_roll_deg": .., "gimbal_pitch_deg": .., "gimbal_yaw_deg": ..,  # absolute (earth)
     "armed": true, "landed": false, "camera_stalled": false, "gnss_ok": true,
     "wind_ned_m_s": [n, e, d]}

The camera sits at the vehicle position (gimbal offset neglected, < 0.2 m on an M300).
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

DEFAULT_TRUTH_PORT = 14660


@dataclass(frozen=True, slots=True)
class TruthState:
    """One true-state sample (see the module doc for the fields and units)."""

    seq: int
    t_s: float
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    q_enu_from_body_wxyz: np.ndarray
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    gimbal_roll_deg: float
    gimbal_pitch_deg: float
    gimbal_yaw_deg: float
    armed: bool
    landed: bool
    camera_stalled: bool
    gnss_ok: bool
    received_monotonic_s: float = 0.0

    def to_json(self) -> bytes:
        d = {"v": 1, "seq": self.seq, "t_s": self.t_s,
             "home_lat_deg": self.home_lat_deg, "home_lon_deg": self.home_lon_deg,
             "home_alt_m": self.home_alt_m, "lat_deg": self.lat_deg, "lon_deg": self.lon_deg,
             "alt_m": self.alt_m, "enu_m": [float(x) for x in self.enu_m],
             "vel_enu_m_s": [float(x) for x in self.vel_enu_m_s],
             "q_enu_from_body_wxyz": [float(x) for x in self.q_enu_from_body_wxyz],
             "roll_deg": self.roll_deg, "pitch_deg": self.pitch_deg, "yaw_deg": self.yaw_deg,
             "gimbal_roll_deg": self.gimbal_roll_deg, "gimbal_pitch_deg": self.gimbal_pitch_deg,
             "gimbal_yaw_deg": self.gimbal_yaw_deg, "armed": self.armed, "landed": self.landed,
             "camera_stalled": self.camera_stalled, "gnss_ok": self.gnss_ok}
        return json.dumps(d, separators=(",", ":")).encode()

    @staticmethod
    def from_json(data: bytes, received_monotonic_s: float = 0.0) -> "TruthState":
        d = json.loads(data)
        if d.get("v") != 1:
            raise ValueError(f"truth datagram version {d.get('v')!r} != 1")
        return TruthState(
            seq=int(d["seq"]), t_s=float(d["t_s"]), home_lat_deg=float(d["home_lat_deg"]),
            home_lon_deg=float(d["home_lon_deg"]), home_alt_m=float(d["home_alt_m"]),
            lat_deg=float(d["lat_deg"]), lon_deg=float(d["lon_deg"]), alt_m=float(d["alt_m"]),
            enu_m=np.asarray(d["enu_m"], float), vel_enu_m_s=np.asarray(d["vel_enu_m_s"], float),
            q_enu_from_body_wxyz=np.asarray(d["q_enu_from_body_wxyz"], float),
            roll_deg=float(d["roll_deg"]), pitch_deg=float(d["pitch_deg"]), yaw_deg=float(d["yaw_deg"]),
            gimbal_roll_deg=float(d["gimbal_roll_deg"]), gimbal_pitch_deg=float(d["gimbal_pitch_deg"]),
            gimbal_yaw_deg=float(d["gimbal_yaw_deg"]), armed=bool(d["armed"]),
            landed=bool(d["landed"]), camera_stalled=bool(d["camera_stalled"]),
            gnss_ok=bool(d["gnss_ok"]), received_monotonic_s=received_monotonic_s)


class TruthPublisher:
    """Sends TruthState datagrams to localhost ports (best effort, never blocks)."""

    def __init__(self, ports: list[int] | tuple[int, ...], host: str = "127.0.0.1") -> None:
        self._targets = [(host, int(p)) for p in ports]
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)

    def publish(self, state: TruthState) -> None:
        data = state.to_json()
        for t in self._targets:
            try:
                self._sock.sendto(data, t)
            except (BlockingIOError, ConnectionRefusedError, OSError):
                pass

    def close(self) -> None:
        self._sock.close()


class TruthReceiver:
    """Latest-value, thread-safe receiver of the truth channel.

    Use as a context manager; a background thread keeps the newest sample and a short
    history (for interpolation at a frame's capture time).

    Parameters
    ----------
    port : UDP port to bind on 127.0.0.1 (0: pick a free one, see `.port`)
    history : number of samples kept
    """

    def __init__(self, port: int = DEFAULT_TRUTH_PORT, history: int = 512) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", int(port)))
        self._sock.settimeout(0.2)
        self.port = self._sock.getsockname()[1]
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._latest: TruthState | None = None
        self._history: deque[TruthState] = deque(maxlen=history)
        self._stop = threading.Event()
        self.n_received = 0
        self.n_bad = 0
        self._thread = threading.Thread(target=self._run, name=f"truth-rx-{self.port}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            try:
                st = TruthState.from_json(data, time.monotonic())
            except (ValueError, KeyError, TypeError):
                self.n_bad += 1
                continue
            with self._cond:
                self._latest = st
                self._history.append(st)
                self.n_received += 1
                self._cond.notify_all()

    def latest(self) -> TruthState | None:
        """The newest sample, or None before the first one."""
        with self._lock:
            return self._latest

    def history(self) -> list[TruthState]:
        with self._lock:
            return list(self._history)

    def wait(self, timeout_s: float, newer_than_seq: int = -1) -> TruthState | None:
        """Block until a sample with seq > newer_than_seq arrives (None on timeout)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._latest is None or self._latest.seq <= newer_than_seq:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self._latest

    def at(self, t_s: float) -> TruthState | None:
        """The sample nearest to simulation time t_s in the history."""
        with self._lock:
            if not self._history:
                return None
            return min(self._history, key=lambda s: abs(s.t_s - t_s))

    def close(self) -> None:
        self._stop.set()
        self._sock.close()
        self._thread.join(timeout=1.0)

    def __enter__(self) -> "TruthReceiver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

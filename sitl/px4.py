"""Start and stop real PX4 SITL (SIH quadrotor) from ../shared/px4-sitl for dry runs and tests.

The binary directory comes from the ``INSPECTOR_PX4_SITL`` environment variable, default
``../shared/px4-sitl`` relative to the repository root. Each instance N gets its own work
dir; PX4 then sends its offboard/API link to 127.0.0.1:14540+N (system id N+1).

The shared build ships its ``bin/px4-<module>`` command aliases as non-executable text
files, so PX4's startup script cannot run them ("px4-param: Permission denied" and no
airframe). `Px4Sitl.start` therefore puts a private directory of executable symlinks
(``WORKDIR/px4-aliases/px4-<module> -> bin/px4``) on PATH; PX4 dispatches on argv[0].
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from inspector.errors import SimulatorError

REPO_ROOT = Path(__file__).resolve().parents[1]


def px4_sitl_dir() -> Path:
    """The PX4 SITL binary directory (INSPECTOR_PX4_SITL or ../shared/px4-sitl)."""
    env = os.environ.get("INSPECTOR_PX4_SITL")
    return Path(env).expanduser().resolve() if env else (REPO_ROOT.parent / "shared" / "px4-sitl").resolve()


def px4_available() -> tuple[bool, str]:
    """(True, "") if PX4 SITL can be started here, else (False, the reason)."""
    d = px4_sitl_dir()
    if not (d / "start.sh").is_file() or not (d / "bin" / "px4").is_file():
        return False, f"PX4 SITL not found at {d} (set INSPECTOR_PX4_SITL to a dir with start.sh and bin/px4)"
    if not os.access(d / "bin" / "px4", os.X_OK):
        return False, f"{d / 'bin' / 'px4'} is not executable"
    return True, ""


@dataclass(frozen=True, slots=True)
class Px4Home:
    lat_deg: float
    lon_deg: float
    alt_m: float


class Px4Sitl:
    """One PX4 SITL instance (start.sh / stop.sh wrapper).

    Parameters
    ----------
    workdir : fresh, writable work directory (parameters, logs, dataman)
    instance : PX4 instance N (MAVLink to udp 14540+N, system id N+1)
    home : optional home position (PX4_HOME_LAT/LON/ALT)
    """

    def __init__(self, workdir: Path, instance: int = 0, home: Px4Home | None = None) -> None:
        ok, why = px4_available()
        if not ok:
            raise SimulatorError(why)
        if not 0 <= instance <= 9:
            # PX4's rcS sends the onboard link to 14540+N only for N <= 9 (14549 above)
            raise SimulatorError(f"PX4 instance {instance}: must be 0..9")
        self.dir = px4_sitl_dir()
        self.workdir = Path(workdir)
        self.instance = instance
        self.home = home
        self.pid: int | None = None

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://0.0.0.0:{14540 + self.instance}"

    @property
    def sysid(self) -> int:
        return self.instance + 1

    def _alias_dir(self) -> Path:
        alias = self.workdir / "px4-aliases"
        alias.mkdir(parents=True, exist_ok=True)
        px4 = self.dir / "bin" / "px4"
        for f in (self.dir / "bin").iterdir():
            if f.name.startswith("px4-") and f.name != "px4-alias.sh" and not os.access(f, os.X_OK):
                link = alias / f.name
                if not link.exists():
                    link.symlink_to(px4)
        return alias

    def start(self, timeout_s: float = 40.0) -> int:
        """Start PX4 and wait until it is ready for takeoff; returns the PID."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env["PATH"] = env.get("PATH", "/usr/bin:/bin") + os.pathsep + str(self._alias_dir())
        if self.home:
            env.update(PX4_HOME_LAT=f"{self.home.lat_deg:.8f}", PX4_HOME_LON=f"{self.home.lon_deg:.8f}",
                       PX4_HOME_ALT=f"{self.home.alt_m:.3f}")
        for stale in (Path(f"/tmp/px4-sock-{self.instance}"), Path(f"/tmp/px4_lock-{self.instance}")):
            try:
                stale.unlink()
            except OSError:
                pass
        try:
            out = subprocess.run([str(self.dir / "start.sh"), str(self.workdir), str(self.instance)], env=env,
                                 capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            raise SimulatorError(f"PX4 SITL instance {self.instance} not ready after {timeout_s:.0f} s; "
                                 f"see {self.workdir / 'px4.log'}") from None
        if out.returncode != 0:
            log = (self.workdir / "px4.log")
            tail = log.read_text(errors="replace")[-600:] if log.exists() else ""
            self.stop()
            raise SimulatorError(f"PX4 SITL start failed (rc {out.returncode}): {out.stderr.strip()} {tail}")
        self.pid = int(out.stdout.strip().splitlines()[-1])
        return self.pid

    def stop(self) -> None:
        subprocess.run([str(self.dir / "stop.sh"), str(self.workdir)], capture_output=True, timeout=20)
        self.pid = None

    def log_text(self) -> str:
        p = self.workdir / "px4.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def remove_workdir(self) -> None:
        shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> "Px4Sitl":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def wait_port_free(port: int, timeout_s: float = 5.0) -> None:
    """Sleep until nothing is bound to UDP `port` on localhost (best effort)."""
    import socket
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("0.0.0.0", port))
            return
        except OSError:
            time.sleep(0.1)
        finally:
            s.close()

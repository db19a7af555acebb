"""Fault injection: the command-line / control-channel grammar and the schedule.

Grammar (one fault per ``--fault`` option or control-channel line)::

    KIND[:VALUE]@T_S        scheduled at simulation time T_S [s]
    KIND[:VALUE]            (control channel only) applied now

    gnss_off[:DURATION_S]@T    GNSS receiver delivers no fix (forever, or for DURATION_S)
    gnss_on@T                  GNSS back
    gnss_jump:METRES@T         GNSS position steps by METRES (horizontal, random heading)
    link_loss:DURATION_S@T     no MAVLink in either direction for DURATION_S
    camera_stall:DURATION_S@T  the simulated camera delivers no frame (truth flag)
    gust:SPEED_M_S@T           a 1-cosine wind gust of SPEED_M_S lasting 5 s
    battery_low@T              battery drops to 14 % (below PX4's BAT_LOW_THR 15 %)

Examples: ``gnss_off@30``, ``gnss_jump:5@40``, ``link_loss:3@50``, ``camera_stall:2@20``,
``gust:8@30``, ``battery_low@60``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from inspector.errors import SimulatorError

# kind -> (value required, default value, value meaning)
FAULT_KINDS: dict[str, tuple[bool, float, str]] = {
    "gnss_off": (False, math.inf, "duration_s"),
    "gnss_on": (False, 0.0, "-"),
    "gnss_jump": (True, 0.0, "metres"),
    "link_loss": (True, 0.0, "duration_s"),
    "camera_stall": (True, 0.0, "duration_s"),
    "gust": (True, 0.0, "speed_m_s"),
    "battery_low": (False, 0.14, "remaining fraction"),
}

_RE = re.compile(r"^\s*([a-z_]+)(?::([^@\s]+))?(?:@([^@\s]+))?\s*$")


@dataclass(frozen=True, slots=True)
class Fault:
    """One fault: `kind` with `value` (units per kind, see module doc) at `t_s` (None = now)."""

    kind: str
    value: float
    t_s: float | None

    def describe(self) -> str:
        at = "now" if self.t_s is None else f"t={self.t_s:g} s"
        return f"{self.kind}:{self.value:g}@{at}"


def parse_fault(spec: str, require_time: bool = True) -> Fault:
    """Parse one fault spec (see the module grammar); raise SimulatorError naming the spec."""
    m = _RE.match(spec)
    if not m:
        raise SimulatorError(f"--fault {spec!r}: expected KIND[:VALUE]@T_S, e.g. 'gnss_jump:5@40'")
    kind, value_s, t_s = m.groups()
    if kind not in FAULT_KINDS:
        raise SimulatorError(f"--fault {spec!r}: unknown kind {kind!r}; known: {', '.join(FAULT_KINDS)}")
    needs_value, default, meaning = FAULT_KINDS[kind]
    if value_s is None:
        if needs_value:
            raise SimulatorError(f"--fault {spec!r}: {kind} needs a value ({meaning}), e.g. {kind}:3@20")
        value = default
    else:
        try:
            value = float(value_s)
        except ValueError:
            raise SimulatorError(f"--fault {spec!r}: value {value_s!r} ({meaning}) is not a number") from None
        if not math.isfinite(value) or value < 0:
            raise SimulatorError(f"--fault {spec!r}: value {value_s!r} ({meaning}) must be finite and >= 0")
    if t_s is None:
        if require_time:
            raise SimulatorError(f"--fault {spec!r}: missing '@T_S' (simulation time in seconds)")
        t = None
    else:
        try:
            t = float(t_s)
        except ValueError:
            raise SimulatorError(f"--fault {spec!r}: time {t_s!r} is not a number of seconds") from None
        if not math.isfinite(t) or t < 0:
            raise SimulatorError(f"--fault {spec!r}: time {t_s!r} must be finite and >= 0")
    return Fault(kind, value, t)


class FaultSchedule:
    """Faults ordered by time; `due(t_s)` pops the ones whose time has come."""

    def __init__(self, faults: list[Fault] | tuple[Fault, ...] = ()) -> None:
        self._pending = sorted(faults, key=lambda f: f.t_s if f.t_s is not None else -1.0)

    def add(self, fault: Fault) -> None:
        self._pending.append(fault)
        self._pending.sort(key=lambda f: f.t_s if f.t_s is not None else -1.0)

    def due(self, t_s: float) -> list[Fault]:
        out = []
        while self._pending and (self._pending[0].t_s is None or self._pending[0].t_s <= t_s):
            out.append(self._pending.pop(0))
        return out

    def __len__(self) -> int:
        return len(self._pending)

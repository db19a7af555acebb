"""The live terminal dashboard: one rich Live, rendered from an immutable snapshot at ~4 Hz.

The controller publishes a fresh `MissionSnapshot` whenever something changes; the dashboard
task only reads the latest one, so rendering can never slow the flight loops down.
`--headless` replaces the Live with periodic log lines of the same snapshot.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field

from rich.console import Group
from rich.live import Live
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

log = logging.getLogger("inspector.dashboard")


@dataclass(frozen=True, slots=True)
class MissionSnapshot:
    mission: str = ""
    state: str = "starting"
    flight_mode: str = "-"
    armed: bool = False
    in_air: bool = False
    battery_pct: float = float("nan")
    gnss: str = "-"
    altitude_m: float = float("nan")
    speed_m_s: float = float("nan")
    vision_offset_m: tuple[float, float, float] | None = None
    detector: str = "-"
    detector_hz: float = 0.0
    detector_ms: float = float("nan")
    pose_source: str = "-"
    eps_r_px: float = float("nan")
    n_points: int = 0
    row: int | None = None
    bench: int | None = None
    modules_done: int = 0
    modules_total: int = 0
    standoff_err_m: float = float("nan")
    view_angle_err_deg: float = float("nan")
    setpoint_hz: float = 0.0
    elapsed_s: float = 0.0
    events: tuple[str, ...] = field(default_factory=tuple)


def _f(v: float, fmt: str = "{:.2f}", unit: str = "") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v) + unit


def render(s: MissionSnapshot):
    """Snapshot -> rich renderable."""
    head = Table.grid(expand=True, padding=(0, 2))
    for _ in range(4):
        head.add_column()
    head.add_row(Text(s.mission, style="bold"), Text(s.state.upper(), style="bold cyan"),
                 f"mode {s.flight_mode}", f"{'ARMED' if s.armed else 'disarmed'}{' / in air' if s.in_air else ''}")
    head.add_row(f"battery {_f(s.battery_pct, '{:.0f}', ' %')}", f"GNSS {s.gnss}",
                 f"alt {_f(s.altitude_m, '{:.1f}', ' m')}", f"speed {_f(s.speed_m_s, '{:.1f}', ' m/s')}")

    vis = Table(show_header=False, box=None, padding=(0, 1))
    vis.add_column(style="dim")
    vis.add_column()
    off = "-" if s.vision_offset_m is None else "({:+.2f}, {:+.2f}, {:+.2f}) m".format(*s.vision_offset_m)
    vis.add_row("detector", f"{s.detector}  {s.detector_hz:.1f} Hz  {_f(s.detector_ms, '{:.1f}', ' ms')}")
    vis.add_row("pose", f"{s.pose_source}  eps_r {_f(s.eps_r_px, '{:.2f}', ' px')}  points {s.n_points}")
    vis.add_row("vision - GNSS", off)
    vis.add_row("row / bench", f"{'-' if s.row is None else s.row} / {'-' if s.bench is None else s.bench}")
    vis.add_row("standoff error", _f(s.standoff_err_m, "{:+.2f}", " m"))
    vis.add_row("view-angle error", _f(s.view_angle_err_deg, "{:+.1f}", " deg"))
    vis.add_row("setpoints", f"{s.setpoint_hz:.1f} Hz")
    vis.add_row("elapsed", f"{s.elapsed_s:.0f} s")

    total = max(1, s.modules_total)
    bar = Table.grid(expand=True)
    bar.add_column(ratio=1)
    bar.add_column(justify="right")
    bar.add_row(ProgressBar(total=total, completed=s.modules_done), f" {s.modules_done}/{s.modules_total} modules")

    ev = Text("\n".join(s.events[-8:]) or "-", style="dim")
    return Panel(Group(head, Text(""), vis, Text(""), bar, Panel(ev, title="events", border_style="dim")),
                 title="Inspector", border_style="cyan")


class SnapshotBox:
    """Holds the latest snapshot (single writer: the controller)."""

    def __init__(self, snapshot: MissionSnapshot | None = None) -> None:
        self.value = snapshot or MissionSnapshot()


async def run_dashboard(box: SnapshotBox, stop: asyncio.Event, headless: bool, rate_hz: float = 4.0,
                        log_every_s: float = 5.0) -> None:
    """Render the latest snapshot at `rate_hz` until `stop` is set."""
    period = 1.0 / rate_hz
    if headless:  # the controller logs every event itself: here only a periodic status line
        t = 0.0
        while not stop.is_set():
            s = box.value
            if t >= log_every_s:
                log.info("%s | row %s | %d/%d modules | offset %s | %.1f Hz setpoints", s.state, s.row,
                         s.modules_done, s.modules_total,
                         "-" if s.vision_offset_m is None else "({:+.2f},{:+.2f},{:+.2f})".format(*s.vision_offset_m),
                         s.setpoint_hz)
                t = 0.0
            try:
                await asyncio.wait_for(stop.wait(), period)
            except asyncio.TimeoutError:
                t += period
        return
    with Live(render(box.value), refresh_per_second=rate_hz, transient=False) as live:
        while not stop.is_set():
            live.update(render(box.value))
            try:
                await asyncio.wait_for(stop.wait(), period)
            except asyncio.TimeoutError:
                pass
        live.update(render(box.value))

"""Safety monitor decisions on a fake clock."""

import pytest

from inspector.mission.safety import Action, SafetyMonitor, SafetyParams, VehicleSnapshot, Watchdog


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _healthy(**kw):
    d = dict(battery_pct=80.0, horizontal_dist_from_home_m=20.0, height_above_home_m=10.0, gnss_ok=True, in_air=True)
    d.update(kw)
    return VehicleSnapshot(**d)


def _beat_all(w):
    for n in ("telemetry", "guidance", "localizer", "camera", "pose"):
        w.beat(n)


def test_all_fresh_continues():
    c = Clock(); w = Watchdog(c); m = SafetyMonitor(SafetyParams(), w)
    _beat_all(w)
    assert m.evaluate(_healthy()).action is Action.CONTINUE


def test_vision_loss_holds_then_falls_back_to_gnss():
    c = Clock(); w = Watchdog(c); m = SafetyMonitor(SafetyParams(pose_timeout_s=1.0, vision_loss_hold_s=4.0), w)
    _beat_all(w)
    for dt in (0.5, 1.0, 1.0, 1.0, 1.0):
        c.t += dt
        for n in ("telemetry", "guidance", "localizer", "camera"):
            w.beat(n)
        d = m.evaluate(_healthy())
    assert c.t - 100.0 == pytest.approx(4.5)
    assert d.action is Action.HOLD  # lost since t=101.5 (age > 1 s), held 3 s < 4 s
    c.t += 1.5; [w.beat(n) for n in ("telemetry", "guidance", "localizer", "camera")]
    d = m.evaluate(_healthy())
    assert d.action is Action.GNSS_ONLY and "GNSS" in d.reason
    w.beat("pose")
    assert m.evaluate(_healthy()).action is Action.CONTINUE  # vision back: normal again


def test_vision_loss_rtl_by_config():
    c = Clock(); w = Watchdog(c); m = SafetyMonitor(SafetyParams(vision_loss_action="rtl", vision_loss_hold_s=1.0), w)
    _beat_all(w)
    c.t += 2.0; [w.beat(n) for n in ("telemetry", "guidance", "localizer", "camera")]
    m.evaluate(_healthy())
    c.t += 1.5; [w.beat(n) for n in ("telemetry", "guidance", "localizer", "camera")]
    assert m.evaluate(_healthy()).action is Action.RTL


def test_stalled_guidance_loop_holds():
    c = Clock(); w = Watchdog(c); m = SafetyMonitor(SafetyParams(loop_stall_s=0.5), w)
    _beat_all(w)
    c.t += 1.0; [w.beat(n) for n in ("telemetry", "localizer", "camera", "pose")]
    d = m.evaluate(_healthy())
    assert d.action is Action.HOLD and "guidance" in d.reason


def test_battery_and_geofence_escalate():
    c = Clock(); w = Watchdog(c); m = SafetyMonitor(SafetyParams(), w)
    _beat_all(w)
    assert m.evaluate(_healthy(battery_pct=15)).action is Action.RTL
    assert m.evaluate(_healthy(battery_pct=5)).action is Action.LAND
    assert m.evaluate(_healthy(horizontal_dist_from_home_m=900)).action is Action.RTL


def test_camera_stall_only_matters_during_inspection():
    c = Clock(); w = Watchdog(c); m = SafetyMonitor(SafetyParams(camera_timeout_s=1.0), w, vision_required=False)
    _beat_all(w)
    c.t += 2.0; [w.beat(n) for n in ("telemetry", "guidance", "localizer", "pose")]
    assert m.evaluate(_healthy()).action is Action.CONTINUE
    m.set_vision_required(True)
    d = m.evaluate(_healthy())
    assert d.action is Action.HOLD and "camera" in d.reason


def test_invalid_action_is_rejected():
    with pytest.raises(ValueError, match="vision_loss_action"):
        SafetyParams(vision_loss_action="panic")

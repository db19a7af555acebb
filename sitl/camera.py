"""The simulated gimbal camera: renders the TRUE world from the TRUE pose, like a real camera.

    state source --(latest true position + absolute gimbal angles)--> SimCamera (thread)
        -> Renderer (truth plant, lens distortion, exposure, motion blur, noise)
        -> Frame(index, t_s on the app's monotonic clock, BGR image, truth for the recorder)

Two state sources:

- `TruthStateSource`: the embedded simulator's truth side channel (sitl/truth_channel.py),
  the vehicle's true position and gimbal, including its "camera stalled" fault flag.
- `MavlinkStateSource`: for real PX4 SITL (SIH), whose simulated state is what it reports:
  a second, independent pymavlink connection on PX4's other UDP port (the GCS link,
  ``udpin:0.0.0.0:14550`` for instance 0) listening to GLOBAL_POSITION_INT, ATTITUDE and
  GIMBAL_DEVICE_ATTITUDE_STATUS. The application's MAVSDK link is untouched.

Camera behaviour: frames at `rate_hz` (wall clock, never faster than the renderer allows);
capture time = the time of the state sample the frame shows on the application's monotonic
clock (truth channel: its simulation time through the smallest delivery delay seen, like a
hardware-synchronised camera; MAVLink: its arrival time), so telemetry and frames share one clock; exposure = 2^EV with a slow auto-exposure wobble; motion blur
from the vehicle's velocity projected into the image over `exposure_s`; an extra delivery
latency `latency_s` after rendering. `Frame.truth` (a `SimFrameTruth`) is for the recorder
and evaluation only: the controller never hands it to the localizer.

Thermal (``mission.camera = "both"``): with a `sitl.render_thermal.ThermalRenderer` and the
`inspector.thermal.ThermalRig`, every `thermal_every`-th frame also carries the radiometric
640x512 frame of the same trigger (`Frame.thermal_dn`, uint16 centi-kelvin), rendered from the
TRUE thermal camera pose ``rig.thermal_pose(true RGB pose)`` at the RGB capture time plus
``rig.time_offset_s`` (`Frame.thermal_t_s`). The camera renders at the processing rate, so one
thermal frame per processed frame is all the pipeline uses.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from inspector.camera import CameraModel, camera_rotation_from_gimbal
from inspector.errors import CameraError
from inspector.frames import ThreadedSource
from inspector.types import Pose

from sitl.render import Renderer
from sitl.world import World


@dataclass(frozen=True, slots=True)
class CameraState:
    """What the camera needs from the vehicle at one instant.

    lat_deg, lon_deg, alt_m : true position (alt ellipsoidal) [deg, deg, m]
    vel_enu_m_s : velocity ENU [m/s]
    gimbal_yaw_deg, gimbal_pitch_deg, gimbal_roll_deg : absolute gimbal angles [deg]
    t_monotonic_s : arrival time on the application's monotonic clock [s]
    t_sim_s : simulation time of the sample [s] (nan when unknown)
    stalled : the simulator's camera-stall fault is active
    """

    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_enu_m_s: np.ndarray
    gimbal_yaw_deg: float
    gimbal_pitch_deg: float
    gimbal_roll_deg: float
    t_monotonic_s: float
    t_sim_s: float = math.nan
    stalled: bool = False


class TruthStateSource:
    """Camera states from the embedded simulator's truth channel (binds a localhost UDP port)."""

    def __init__(self, port: int = 0) -> None:
        from sitl.truth_channel import TruthReceiver

        self.rx = TruthReceiver(port)
        self.port = self.rx.port

    def latest(self) -> CameraState | None:
        """The newest state, time-stamped like a hardware-synchronised camera: its simulation time
        on the monotonic clock through the smallest delivery delay seen over the last ~256 samples
        (arrival times jitter by up to ~0.3 s on a loaded machine, which would mis-time frames)."""
        s = self.rx.latest()
        if s is None:
            return None
        hist = self.rx.history()[-256:]
        off = min((h.received_monotonic_s - h.t_s for h in hist), default=s.received_monotonic_s - s.t_s)
        t = min(s.t_s + off, s.received_monotonic_s)
        return CameraState(s.lat_deg, s.lon_deg, s.alt_m, np.asarray(s.vel_enu_m_s, float), s.gimbal_yaw_deg,
                           s.gimbal_pitch_deg, s.gimbal_roll_deg, t, s.t_s, s.camera_stalled)

    def truth_at(self, t_monotonic_s: float):
        """The raw TruthState nearest to a monotonic time (for the recorder)."""
        hist = self.rx.history()
        if not hist:
            return None
        return min(hist, key=lambda s: abs(s.received_monotonic_s - t_monotonic_s))

    def close(self) -> None:
        self.rx.close()


class MavlinkStateSource:
    """Camera states from what PX4 SITL reports on a second MAVLink link (pymavlink, own thread).

    Parameters
    ----------
    url : pymavlink connection string, e.g. ``udpin:0.0.0.0:14550`` (PX4's GCS link sends there), or
        ``udpout:127.0.0.1:18570+N`` (PX4 instance N's GCS port: PX4 answers to this link only, so
        other PX4 instances on the machine cannot interfere)
    system_id : only this MAVLink system's messages (None: the first system heard)
    """

    def __init__(self, url: str = "udpin:0.0.0.0:14550", system_id: int | None = None) -> None:
        from pymavlink import mavutil

        try:
            self._conn = mavutil.mavlink_connection(url, source_system=250, source_component=100)
        except OSError as e:
            raise CameraError(f"sim camera: cannot open the MAVLink pose link {url}: {e}") from None
        self.url = url
        self.system_id = system_id
        self._lock = threading.Lock()
        self._pos = None  # (lat, lon, alt, vel_enu, t)
        self._yaw_deg = math.nan
        self._gimbal = None  # (roll, pitch, yaw, yaw is earth-frame)
        self.fixed_pitch_deg = -90.0  # camera pitch when the vehicle reports no gimbal (fixed mount)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="camera-mavlink", daemon=True)
        self._t.start()

    def _run(self) -> None:
        from pymavlink import mavutil

        hb_t = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - hb_t > 1.0:  # a heartbeat so PX4 keeps streaming to this link
                try:
                    self._conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                                  0, 0, 0)
                except OSError:
                    pass
                hb_t = now
            try:
                m = self._conn.recv_match(type=["GLOBAL_POSITION_INT", "ATTITUDE", "GIMBAL_DEVICE_ATTITUDE_STATUS"],
                                          blocking=True, timeout=0.2)
            except OSError:
                continue
            if m is None:
                continue
            if self.system_id is None and m.get_type() == "GLOBAL_POSITION_INT":
                self.system_id = m.get_srcSystem()
            if m.get_srcSystem() != self.system_id:
                continue
            t = time.monotonic()
            kind = m.get_type()
            with self._lock:
                if kind == "GLOBAL_POSITION_INT":
                    v = np.array([m.vy, m.vx, -m.vz], float) / 100.0
                    self._pos = (m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, v, t)
                elif kind == "ATTITUDE":
                    self._yaw_deg = math.degrees(m.yaw) % 360.0
                elif kind == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                    w, x, y, z = m.q
                    # Z-Y-X Euler of the gimbal quaternion (earth frame when the yaw-lock flag is set)
                    roll = math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
                    pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))))
                    yaw = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
                    earth = bool(getattr(m, "flags", 0) & 16)  # GIMBAL_DEVICE_FLAGS_YAW_LOCK
                    self._gimbal = (roll, pitch, yaw, earth)

    def latest(self) -> CameraState | None:
        with self._lock:
            pos, g, vyaw = self._pos, self._gimbal, self._yaw_deg
        if pos is None or math.isnan(vyaw):
            return None
        lat, lon, alt, v, t = pos
        if g is None:
            roll, pitch, yaw = 0.0, self.fixed_pitch_deg, vyaw  # no gimbal reported: fixed mount
        else:
            roll, pitch, gyaw, earth = g
            yaw = gyaw if earth else vyaw + gyaw  # relative (follow) yaw is added to the heading
        return CameraState(lat, lon, alt, v, yaw % 360.0, pitch, roll, t)

    def truth_at(self, t_monotonic_s: float):
        return None

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=1.0)
        try:
            self._conn.close()
        except OSError:
            pass


@dataclass(frozen=True, slots=True)
class SimFrameTruth:
    """What the simulated camera knows about one frame (recorder/evaluation only).

    pose_true : T_truth_from_cam; pose_model : T_model_from_cam (DESIGN.md truth/poses.csv)
    visible_ids, visible_corners_px : modules fully inside and not occluded (truth ids)
    gaps : visible bench gaps (sitl.render.GapTruth)
    t_sim_s : simulation time of the state rendered [s]
    """

    pose_true: Pose
    pose_model: Pose
    visible_ids: tuple[str, ...]
    visible_corners_px: np.ndarray
    gaps: tuple
    t_sim_s: float


@dataclass(frozen=True, slots=True)
class SimCameraParams:
    """rate_hz : frame rate [1/s]; exposure_ev : exposure bias [EV]; exposure_s : shutter time for
    the motion blur [s]; latency_s : extra delivery delay after rendering [s]; noise : sensor noise;
    motion_blur : blur along the image motion; auto_exposure_wobble : relative amplitude of the
    slow exposure variation [-]; state_timeout_s : no fresh state for this long = no frame [s]."""

    rate_hz: float = 5.0
    exposure_ev: float = 0.0
    exposure_s: float = 1.0 / 250.0
    latency_s: float = 0.03
    noise: bool = True
    motion_blur: bool = True
    auto_exposure_wobble: float = 0.05
    state_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        if not (0 < self.rate_hz <= 120):
            raise CameraError(f"sim camera: rate_hz = {self.rate_hz} must be in (0, 120]")
        if self.exposure_s < 0 or self.latency_s < 0:
            raise CameraError("sim camera: exposure_s and latency_s must be >= 0")


def motion_blur_px(cam: CameraModel, pose: Pose, vel_enu_m_s: np.ndarray, depth_m: float,
                   exposure_s: float) -> tuple[float, float]:
    """Image motion of a point at `depth_m` on the optical axis during the exposure [px].

    A camera translating by v*dt sees a point at depth d move by -f * (v_cam_xy * dt) / d.
    """
    v_cam = pose.r_world_from_cam.T @ np.asarray(vel_enu_m_s, float)
    d = max(float(depth_m), 0.5)
    return (float(-cam.fx * v_cam[0] * exposure_s / d), float(-cam.fy * v_cam[1] * exposure_s / d))


class SimCamera(ThreadedSource):
    """A ThreadedSource rendering the world's TRUE plant from the state source's pose.

    Parameters
    ----------
    world : the synthetic world (truth plant + model offset)
    cam : camera model (size of the rendered frames)
    states : TruthStateSource or MavlinkStateSource
    params : SimCameraParams
    seed : renderer noise seed
    with_truth : compute the frame truth (visible modules, gaps) for the recorder
    thermal_renderer : `sitl.render_thermal.ThermalRenderer` of the same world (None: RGB only)
    rig : `inspector.thermal.ThermalRig` mounting of the thermal camera (required with thermal_renderer)
    thermal_every : render the thermal frame on every n-th RGB frame [-]
    primary : "rgb" (the frames are RGB, the thermal frame rides along) or "thermal"
        (``mission.camera = "thermal"``: no RGB rendering; each frame's image is the 8-bit view of
        the thermal frame the detectors see, `thermal_view` with automatic gain (AGC) and
        `palette`, its truth that of the thermal camera, and `thermal_dn` the radiometric frame)
    palette : 8-bit view palette of a thermal primary ("white_hot" or "ironbow")
    """

    def __init__(self, world: World, cam: CameraModel, states, params: SimCameraParams = SimCameraParams(),
                 seed: int = 0, with_truth: bool = True, thermal_renderer=None, rig=None,
                 thermal_every: int = 1, primary: str = "rgb", palette: str = "white_hot") -> None:
        super().__init__("camera-sim")
        if primary not in ("rgb", "thermal"):
            raise CameraError(f"sim camera: primary = {primary!r} must be 'rgb' or 'thermal'")
        if primary == "thermal" and thermal_renderer is None:
            raise CameraError("sim camera: primary = 'thermal' needs a thermal renderer")
        self.primary, self.palette = primary, palette
        self.world, self.cam, self.states, self.params = world, cam, states, params
        # a thermal primary never renders RGB (the RGB renderer's buffers are not even built)
        self.renderer = Renderer(world, cam, seed=seed) if primary == "rgb" else None
        self.with_truth = with_truth
        self._rng = np.random.default_rng([seed, 0xCA3E])
        self._next_t = time.monotonic()
        self._last_state_t = -math.inf
        self.n_rendered = 0
        self.n_stalled = 0
        self.render_ms: list[float] = []
        self.blank_until_s = -math.inf  # vision-loss fault: lens covered until this monotonic time
        if thermal_renderer is not None and rig is None:
            raise CameraError("sim camera: a thermal renderer needs the thermal rig (inspector.thermal.h20t_rig())")
        if int(thermal_every) < 1:
            raise CameraError(f"sim camera: thermal_every = {thermal_every} must be >= 1")
        self.thermal_renderer, self.rig, self.thermal_every = thermal_renderer, rig, int(thermal_every)
        self.provides_thermal = thermal_renderer is not None
        self.n_thermal = 0
        self.thermal_ms: list[float] = []

    def _true_pose(self, st: CameraState) -> Pose:
        p = np.asarray(self.world.truth.frame.to_enu(st.lon_deg, st.lat_deg, st.alt_m), float).reshape(3)
        r = camera_rotation_from_gimbal(st.gimbal_yaw_deg, st.gimbal_pitch_deg, st.gimbal_roll_deg)
        return Pose(r, p)

    def _depth_m(self, pose: Pose) -> float:
        fwd = pose.r_world_from_cam[:, 2]
        dz = self.world.ground_z_m - pose.position_m[2]
        if fwd[2] < -0.05 and dz < 0:
            return min(60.0, dz / fwd[2])
        return 20.0

    def _capture(self):
        p = self.params
        period = 1.0 / p.rate_hz
        while not self._stop.is_set():
            now = time.monotonic()
            if now < self._next_t:
                time.sleep(min(self._next_t - now, 0.05))
                continue
            self._next_t = max(self._next_t + period, now)  # never try to catch up a burst
            st = self.states.latest()
            if st is None or now - st.t_monotonic_s > p.state_timeout_s or st.t_monotonic_s <= self._last_state_t:
                continue
            if st.stalled:
                self.n_stalled += 1
                continue
            self._last_state_t = st.t_monotonic_s
            if now < self.blank_until_s:  # covered lens: a dark, featureless frame
                img = np.full((self.cam.height, self.cam.width, 3), 40, np.uint8)
                return img, None, st.t_monotonic_s
            pose = self._true_pose(st)
            if self.primary == "thermal":
                return self._capture_thermal(st, pose)
            gain = 2.0 ** p.exposure_ev * (1.0 + p.auto_exposure_wobble * math.sin(0.3 * st.t_monotonic_s))
            blur = motion_blur_px(self.cam, pose, st.vel_enu_m_s, self._depth_m(pose), p.exposure_s) \
                if p.motion_blur else (0.0, 0.0)
            t0 = time.perf_counter()
            if self.with_truth:
                img, tr = self.renderer.render_with_truth(pose, t_s=st.t_monotonic_s, exposure=gain,
                                                          motion_blur_px=blur, noise=p.noise)
                truth = SimFrameTruth(pose, self.world.pose_in_model(pose), tr.visible_ids, tr.visible_corners_px,
                                      tr.gaps, st.t_sim_s)
            else:
                img = self.renderer.render(pose, t_s=st.t_monotonic_s, exposure=gain, motion_blur_px=blur,
                                           noise=p.noise)
                truth = None
            self.render_ms.append((time.perf_counter() - t0) * 1e3)
            self.n_rendered += 1
            thermal = None
            if self.thermal_renderer is not None and (self.n_rendered - 1) % self.thermal_every == 0:
                t1 = time.perf_counter()
                t_th = st.t_monotonic_s + self.rig.time_offset_s
                thermal = self.thermal_renderer.render_radiometric(self.rig.thermal_pose(pose), t_s=t_th,
                                                                   noise=p.noise)
                self.thermal_ms.append((time.perf_counter() - t1) * 1e3)
                self.n_thermal += 1
            if p.latency_s > 0:
                time.sleep(p.latency_s)
            if thermal is not None:
                return img, truth, st.t_monotonic_s, thermal, t_th
            return img, truth, st.t_monotonic_s
        return None

    def _capture_thermal(self, st: CameraState, pose_rgb: Pose):
        """One thermal-primary frame: (8-bit view, thermal truth, t, radiometric frame, t) at the
        thermal camera's trigger and its TRUE pose through the rig."""
        from inspector.thermal import dn_from_celsius, thermal_view

        t_th = st.t_monotonic_s + self.rig.time_offset_s
        pose_th = self.rig.thermal_pose(pose_rgb)
        t0 = time.perf_counter()
        if self.with_truth:
            t_c, tr = self.thermal_renderer.render_c_with_truth(pose_th, t_s=t_th, noise=self.params.noise)
            truth = SimFrameTruth(pose_th, self.world.pose_in_model(pose_th), tr.visible_ids, tr.visible_corners_px,
                                  tr.gaps, st.t_sim_s)
        else:
            t_c, truth = self.thermal_renderer.render_c(pose_th, t_s=t_th, noise=self.params.noise), None
        img = thermal_view(t_c, None, self.palette)
        dn = dn_from_celsius(t_c)
        self.thermal_ms.append((time.perf_counter() - t0) * 1e3)
        self.n_thermal += 1
        self.n_rendered += 1
        if self.params.latency_s > 0:
            time.sleep(self.params.latency_s)
        return img, truth, t_th, dn, t_th

    def stop(self) -> None:
        super().stop()

"""Frame sources: where camera images come from (a cv2 URL, a recorded flight, the simulator).

A source runs its own capture thread and keeps only the latest frame (a size-1 latest-value
slot): the pipeline always processes the newest image and never builds up latency. Frames
carry the capture time on the application's monotonic clock, the same clock that stamps
telemetry, so the two can be interpolated against each other.

`Frame.truth` exists only for simulated cameras and is read only by the recorder/evaluation,
never by the localizer (DESIGN.md).

A source with a second, radiometric thermal camera (the simulated H20T with ``mission.camera =
"both"``) delivers the thermal frame of the same trigger with the RGB frame: `Frame.thermal_dn`
(uint16 centi-kelvin, ``T_C = DN * 0.01 - 273.15``, `inspector.thermal`) and its capture time
`Frame.thermal_t_s`; such a source says so with ``provides_thermal = True``. Sources without one
leave both at their defaults (None, nan), so every consumer of RGB frames is unchanged.

A real vehicle's radiometric camera is a separate stream (`OpenCvRadiometricSource`: a UVC/V4L2
Y16 device or any cv2 URL that delivers 16-bit frames unconverted; `FolderRadiometricSource`: 16-bit
TIFF/PNG files for dry runs). `PairedSource` puts the thermal frame nearest in time onto each RGB
frame (``mission.camera = "both"``); `ThermalPrimarySource` makes the thermal stream the camera
itself (``"thermal"``: its 8-bit view is the image the detectors see).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from inspector.errors import CameraError


@dataclass(frozen=True, slots=True)
class Frame:
    index: int  # running number of captured frames
    t_s: float  # capture time, application monotonic clock [s]
    image: np.ndarray  # BGR uint8 HxWx3
    truth: Any = None  # simulator only: whatever the camera knows of the truth (for evaluation)
    thermal_dn: np.ndarray | None = None  # radiometric thermal frame of the same trigger, (H, W) uint16 [cK]
    thermal_t_s: float = math.nan  # its capture time, application monotonic clock [s]


class FrameSource(Protocol):
    def start(self) -> None: ...
    def latest(self, after_index: int = -1) -> Frame | None:
        """Newest frame with index > after_index, or None if there is none yet."""
    def stop(self) -> None: ...
    @property
    def error(self) -> str | None: ...


class LatestFrame:
    """Thread-safe size-1 slot."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frame: Frame | None = None

    def put(self, frame: Frame) -> None:
        with self._lock:
            self._frame = frame

    def get(self, after_index: int = -1) -> Frame | None:
        with self._lock:
            f = self._frame
        return f if f is not None and f.index > after_index else None


class ThreadedSource:
    """Base class: subclasses implement `_capture() -> (image, truth, t_s) | None` (None = end).

    A source with a thermal camera returns ``(image, truth, t_s, thermal_dn, thermal_t_s)`` and sets
    ``provides_thermal = True``.
    """

    provides_thermal = False

    def __init__(self, name: str) -> None:
        self._slot = LatestFrame()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._index = 0
        self._error: str | None = None

    @property
    def error(self) -> str | None:
        return self._error

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def latest(self, after_index: int = -1) -> Frame | None:
        return self._slot.get(after_index)

    def _capture(self):  # pragma: no cover - abstract
        raise NotImplementedError

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                got = self._capture()
                if got is None:
                    break
                self._slot.put(self._frame_of(got))
                self._index += 1
        except Exception as e:  # reported to the controller, which decides (camera stall)
            self._error = f"{type(e).__name__}: {e}"

    def _frame_of(self, got: tuple) -> Frame:
        """The Frame of one `_capture` result."""
        image, truth, t_s = got[:3]
        if len(got) >= 5:
            return Frame(self._index, t_s, image, truth, got[3], float(got[4]))
        return Frame(self._index, t_s, image, truth)


class OpenCvSource(ThreadedSource):
    """Any cv2.VideoCapture URL or device index (RTSP stream of a real gimbal camera, a file)."""

    def __init__(self, url: str) -> None:
        super().__init__("camera-cv2")
        import cv2

        self._cap = cv2.VideoCapture(int(url) if url.isdigit() else url)
        if not self._cap.isOpened():
            raise CameraError(f"--camera {url!r}: cannot open the video source")

    def _capture(self):
        ok, img = self._cap.read()
        if not ok:
            return None
        return img, None, time.monotonic()

    def stop(self) -> None:
        super().stop()
        self._cap.release()


class FolderSource(ThreadedSource):
    """Plays the frames of a flight folder at their recorded rate (for bench and dry runs)."""

    def __init__(self, frame_files: list[Path], frame_t_s: list[float], speed: float = 1.0) -> None:
        super().__init__("camera-folder")
        if not frame_files:
            raise CameraError("the flight folder has no frames")
        self._files, self._t = frame_files, frame_t_s
        self._k = 0
        self._speed = speed
        self._t0: float | None = None

    def _capture(self):
        import cv2

        if self._k >= len(self._files):
            return None
        if self._t0 is None:
            self._t0 = time.monotonic() - self._t[0] / self._speed
        due = self._t0 + self._t[self._k] / self._speed
        time.sleep(max(0.0, due - time.monotonic()))
        img = cv2.imread(str(self._files[self._k]), cv2.IMREAD_COLOR)
        if img is None:
            raise CameraError(f"{self._files[self._k]}: cannot read image")
        self._k += 1
        return img, None, time.monotonic()


# --------------------------------------------------------------------------- radiometric thermal streams


def radiometric_dn(raw: np.ndarray, source: str, shape_hw: tuple[int, int] | None = None) -> np.ndarray:
    """A 16-bit radiometric frame as (H, W) uint16, from what a capture delivers.

    Accepted: (H, W) uint16 (TIFF/PNG files, cv2 backends that keep the depth); (H, W, 2) uint8
    (Y16 bytes, little-endian); a flat uint8 buffer of 2 H W bytes (V4L2 with
    ``CAP_PROP_CONVERT_RGB`` off) when `shape_hw` is given. Anything else (an 8-bit or colour
    frame: the stream is not radiometric) is a CameraError naming `source`, the shape and dtype.
    """
    a = np.asarray(raw)
    if a.dtype == np.uint16 and a.ndim == 2:
        return a
    if a.dtype == np.uint16 and a.ndim == 3 and a.shape[2] == 1:
        return a[:, :, 0]
    if a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 2:
        return np.ascontiguousarray(a).view("<u2")[:, :, 0]
    if a.dtype == np.uint8 and shape_hw is not None and a.size == 2 * shape_hw[0] * shape_hw[1]:
        return np.ascontiguousarray(a).reshape(-1).view("<u2").reshape(shape_hw)
    raise CameraError(f"{source}: frame of shape {a.shape} and dtype {a.dtype} is not a 16-bit radiometric frame "
                      f"((H, W) uint16 centi-kelvin, or Y16 bytes with --thermal-size)")


class RadiometricSource(ThreadedSource):
    """Base of the thermal streams: `_capture() -> (dn, None, t_s)`; keeps the last `keep` frames
    so that `nearest(t_s)` can pair a thermal frame with an RGB frame of another stream."""

    def __init__(self, name: str, keep: int = 16) -> None:
        super().__init__(name)
        self._recent: deque[Frame] = deque(maxlen=keep)
        self._recent_lock = threading.Lock()

    def _frame_of(self, got: tuple) -> Frame:
        dn, _, t_s = got
        f = Frame(self._index, t_s, dn, None, dn, t_s)
        with self._recent_lock:
            self._recent.append(f)
        return f

    def nearest(self, t_s: float) -> Frame | None:
        """The kept thermal frame captured nearest to `t_s` (None before the first)."""
        with self._recent_lock:
            kept = list(self._recent)
        return min(kept, key=lambda f: abs(f.t_s - t_s)) if kept else None


class OpenCvRadiometricSource(RadiometricSource):
    """A radiometric camera through cv2.VideoCapture with the RGB conversion off: a UVC/V4L2 Y16
    device (index or /dev/videoN), or a URL whose backend keeps 16-bit frames. DN must be
    centi-kelvin (``T_C = DN * 0.01 - 273.15``, the common "TLinear" 0.01 K output)."""

    def __init__(self, url: str, shape_hw: tuple[int, int] | None = None) -> None:
        super().__init__("thermal-cv2")
        import cv2

        self.url, self.shape_hw = url, shape_hw
        self._cap = cv2.VideoCapture(int(url) if url.isdigit() else url)
        if not self._cap.isOpened():
            raise CameraError(f"--thermal {url!r}: cannot open the radiometric video source")
        self._cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)

    def _capture(self):
        ok, raw = self._cap.read()
        if not ok:
            return None
        return radiometric_dn(raw, f"--thermal {self.url!r}", self.shape_hw), None, time.monotonic()

    def stop(self) -> None:
        super().stop()
        self._cap.release()


class FolderRadiometricSource(RadiometricSource):
    """16-bit TIFF/PNG radiometric frames of a folder (sorted by name), played at `rate_hz`."""

    def __init__(self, folder: Path, rate_hz: float, loop: bool = False) -> None:
        super().__init__("thermal-folder")
        folder = Path(folder)
        self.files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".tif", ".tiff", ".png")) \
            if folder.is_dir() else []
        if not self.files:
            raise CameraError(f"--thermal {str(folder)!r}: no .tif/.tiff/.png radiometric frames in the folder")
        if not rate_hz > 0:
            raise CameraError(f"--thermal {str(folder)!r}: rate {rate_hz!r} Hz must be > 0")
        self.period_s, self.loop = 1.0 / float(rate_hz), loop
        self._k = 0
        self._due: float | None = None

    def _capture(self):
        import cv2

        if self._k >= len(self.files):
            if not self.loop:
                return None
            self._k = 0
        now = time.monotonic()
        self._due = now if self._due is None else self._due + self.period_s
        time.sleep(max(0.0, self._due - now))
        path = self.files[self._k]
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise CameraError(f"{path}: cannot read the radiometric frame")
        self._k += 1
        return radiometric_dn(raw, str(path)), None, time.monotonic()


class _ChainedSource(ThreadedSource):
    """A source built on other sources (`inputs`, started and stopped with it) that takes each
    new frame of its `lead` input (`_next_lead`) and makes its own frame of it."""

    provides_thermal = True

    def __init__(self, name: str, lead, inputs: tuple) -> None:
        super().__init__(name)
        self._lead, self._inputs = lead, inputs
        self._last = -1

    def start(self) -> None:
        for src in self._inputs:
            src.start()
        super().start()

    def stop(self) -> None:
        super().stop()
        for src in self._inputs:
            src.stop()

    def _next_lead(self) -> Frame | None:
        """The lead's next frame (None: stopped, or the lead failed; its error says why)."""
        while not self._stop.is_set():
            f = self._lead.latest(self._last)
            if f is not None:
                self._last = f.index
                return f
            if self._lead.error:
                return None
            time.sleep(0.002)
        return None


class PairedSource(_ChainedSource):
    """RGB frames of `rgb` with the thermal frame of `thermal` captured nearest in time
    (``mission.camera = "both"``): `Frame.thermal_dn`, `Frame.thermal_t_s`. A thermal frame more
    than `max_skew_s` away is not attached (the RGB frame still flows: localization goes on, that
    frame cuts no radiometric patch); the pipeline moves the pose by the telemetry displacement
    between the two capture times."""

    primary = "rgb"

    def __init__(self, rgb, thermal: RadiometricSource, max_skew_s: float = 0.1) -> None:
        super().__init__("camera-paired", rgb, (rgb, thermal))
        if not max_skew_s > 0:
            raise CameraError(f"paired source: max_skew_s = {max_skew_s!r} must be > 0")
        self.rgb, self.thermal, self.max_skew_s = rgb, thermal, float(max_skew_s)
        self.n_paired = self.n_unpaired = 0

    @property
    def error(self) -> str | None:
        return self._error or self.rgb.error or (f"thermal: {self.thermal.error}" if self.thermal.error else None)

    def _capture(self):
        f = self._next_lead()
        if f is None:
            return None
        th = self.thermal.nearest(f.t_s)
        if th is None or abs(th.t_s - f.t_s) > self.max_skew_s:
            self.n_unpaired += 1
            return f.image, f.truth, f.t_s, None, math.nan
        self.n_paired += 1
        return f.image, f.truth, f.t_s, th.thermal_dn, th.t_s


class ThermalPrimarySource(_ChainedSource):
    """The thermal stream as the camera (``mission.camera = "thermal"``): the image is the 8-bit
    view of each radiometric frame (automatic gain, `inspector.thermal.thermal_view`, the view the
    simulated thermal camera gives the detectors), the radiometric frame rides along."""

    primary = "thermal"

    def __init__(self, thermal: RadiometricSource, palette: str = "white_hot") -> None:
        super().__init__("camera-thermal", thermal, (thermal,))
        self.thermal, self.palette = thermal, palette

    @property
    def error(self) -> str | None:
        return self._error or self.thermal.error

    def _capture(self):
        from inspector.thermal import celsius_from_dn, thermal_view

        f = self._next_lead()
        if f is None:
            return None
        return thermal_view(celsius_from_dn(f.thermal_dn), None, self.palette), None, f.t_s, f.thermal_dn, f.t_s

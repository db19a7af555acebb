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
"""

from __future__ import annotations

import math
import threading
import time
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
                image, truth, t_s = got[:3]
                if len(got) >= 5:
                    self._slot.put(Frame(self._index, t_s, image, truth, got[3], float(got[4])))
                else:
                    self._slot.put(Frame(self._index, t_s, image, truth))
                self._index += 1
        except Exception as e:  # reported to the controller, which decides (camera stall)
            self._error = f"{type(e).__name__}: {e}"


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

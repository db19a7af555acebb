"""Frame sources keep only the newest frame and stamp it on the monotonic clock."""

import time

import cv2
import numpy as np
import pytest

from inspector.errors import CameraError
from inspector.frames import FolderSource, LatestFrame, Frame, OpenCvSource


def test_latest_slot_returns_only_newer_frames():
    s = LatestFrame()
    assert s.get() is None
    s.put(Frame(3, 1.0, np.zeros((2, 2, 3), np.uint8)))
    assert s.get(-1).index == 3
    assert s.get(3) is None


def test_folder_source_plays_at_recorded_rate(tmp_path):
    files = []
    for k in range(4):
        p = tmp_path / f"{k:06d}.png"
        cv2.imwrite(str(p), np.full((8, 8, 3), 10 * k, np.uint8))
        files.append(p)
    src = FolderSource(files, [0.0, 0.1, 0.2, 0.3], speed=1.0)
    t0 = time.monotonic()
    src.start()
    seen = []
    last = -1
    while time.monotonic() - t0 < 3.0 and len(seen) < 4:
        f = src.latest(last)
        if f is not None:
            seen.append(f)
            last = f.index
        time.sleep(0.005)
    src.stop()
    assert [f.index for f in seen] == [0, 1, 2, 3]
    assert seen[-1].t_s - seen[0].t_s == pytest.approx(0.3, abs=0.15)
    assert int(seen[2].image[0, 0, 0]) == 20


def test_unopenable_url_is_a_clear_error():
    with pytest.raises(CameraError, match="cannot open"):
        OpenCvSource("/nonexistent/video.mp4")

"""Benchmark: CNN detector latency per stage at 1920x1080 input, 2 onnxruntime threads.

    .venv/bin/python -m bench.bench_detectors [--repeat 100]

For every model in weights/manifest.toml (unet, preseg, yolo) reports median and p95 of the
pre, infer, post and total stages [ms] on a 1920x1080 PV scene, after 5 warm-up frames,
plus the process CPU time per call (all threads; ``cpu_ms``) and the 1-minute load average
before and after (wall-clock times on a shared, loaded machine overstate the latency; CPU
time per frame does not depend on the other jobs as much).
Targets (issue 3): U-Net <= 15 ms median and <= 25 ms p95 total, YOLO <= 60 ms median.
Models absent from the manifest are reported as {"available": false, "reason": ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

TARGETS = {"unet": {"median_ms": 15.0, "p95_ms": 25.0}, "yolo": {"median_ms": 60.0}}


_SCENE: list = []


def _scene() -> np.ndarray:
    """A 1920x1080 PV scene: frame 10 of a rendered ppa1 replica (sitl), else a cv2 drawing."""
    if _SCENE:
        return _SCENE[0]
    try:
        import tempfile

        import cv2
        from sitl.dataset import make_flight

        with tempfile.TemporaryDirectory() as tmp:
            folder = make_flight("ppa1", f"{tmp}/ppa1", seed=4242, frames=11, progress=False)
            img = cv2.imread(str(folder / "frames" / "000010.jpg"), cv2.IMREAD_COLOR)
            if img is None:
                img = cv2.imread(str(sorted((folder / "frames").iterdir())[-1]), cv2.IMREAD_COLOR)
    except ImportError:
        from inspector.train.synthetic import draw_scene  # numpy/cv2 only (no torch)

        img, _, _ = draw_scene(np.random.default_rng(7), 1920, 1080)
    _SCENE.append(img)
    return img


def _stats(values: list[float]) -> dict:
    a = np.asarray(values)
    return {"median_ms": round(float(np.median(a)), 3), "p95_ms": round(float(np.percentile(a, 95)), 3)}


def _bench(name: str, repeat: int = 100, threads: int = 2) -> dict:
    from inspector.errors import WeightsError
    from inspector.weights import load_manifest

    try:
        load_manifest().entry(name)
    except WeightsError as e:
        return {"available": False, "reason": str(e)}
    img = _scene()
    if name == "preseg":
        from inspector.vision.unet import PreSegmenter

        det = PreSegmenter(threads=threads)
        run = lambda: (det.mask(img), det.last_timings_ms)[1]  # noqa: E731
    else:
        from inspector.vision.detector import make_detector

        det = make_detector(name, threads=threads)
        run = lambda: det.detect(img).timings_ms  # noqa: E731
    for _ in range(5):
        run()
    stages: dict[str, list[float]] = {}
    cpu: list[float] = []
    n_det = None
    load0 = os.getloadavg()[0]
    for _ in range(repeat):
        c0 = time.process_time()
        t = run()
        cpu.append((time.process_time() - c0) * 1e3)
        for k, v in t.items():
            stages.setdefault(k, []).append(v)
    load1 = os.getloadavg()[0]
    if name != "preseg":
        n_det = len(det.detect(img).modules)
    out = {"available": True, "input": "1920x1080", "threads": threads, "repeat": repeat,
           "stages": {k: _stats(v) for k, v in stages.items()}, "cpu_ms": _stats(cpu),
           "load_avg_1min": [round(load0, 2), round(load1, 2)], "cpu_count": os.cpu_count(),
           "detections": n_det}
    if name in TARGETS:
        tot = out["stages"]["total"]
        out["targets"] = TARGETS[name]
        out["meets_target"] = all(tot[k] <= v for k, v in TARGETS[name].items())
    return out


def unet_1080p() -> dict:
    return _bench("unet")


def preseg_1080p() -> dict:
    return _bench("preseg")


def yolo_1080p() -> dict:
    return _bench("yolo")


BENCHMARKS = {"unet_1080p": unet_1080p, "preseg_1080p": preseg_1080p, "yolo_1080p": yolo_1080p}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    t0 = time.perf_counter()
    res = {k: _bench(k.split("_")[0], a.repeat, a.threads) for k in BENCHMARKS}
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

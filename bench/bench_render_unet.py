"""Does the shipped U-Net still see what the renderer draws? Detection success of the shipped
U-Net on fresh ppa1/ppa2/ppb replicas (seed 4242, not used in training), so a renderer change
(speed work, appearance) can be checked against the weights trained on the older renders.

    python -m bench.bench_render_unet          # prints the JSON (about a minute on one core)
    python -m bench.bench_render_unet --frames 20 --seeds 4242,5151

Success = fully visible modules matched by a detection with IoU >= 0.5 (greedy), as in
`inspector.train.evaluate.evaluate_folder`; fp = detections matching no module, not even a
border-cut one.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

DATASETS = ("ppa1", "ppa2", "ppb")


def unet_on_renders(frames: int = 40, seeds: tuple[int, ...] = (4242,)) -> dict:
    """Per-dataset and pooled U-Net detection success on freshly rendered replicas.

    Parameters
    ----------
    frames : first N frames of every replica [-]
    seeds : replica seeds (world, noise, trajectory)
    """
    import cv2

    from inspector.train.evaluate import evaluate_folder
    from inspector.vision.unet import UNetDetector
    from sitl.dataset import make_flight

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        det = UNetDetector(threads=1)
        out: dict = {"frames_per_replica": frames, "seeds": list(seeds), "min_iou": 0.5}
        found = possible = 0
        with tempfile.TemporaryDirectory() as tmp:
            for name in DATASETS:
                d_found = d_possible = 0
                fp = n = 0.0
                for seed in seeds:
                    folder = make_flight(name, Path(tmp) / f"{name}_{seed}", seed=seed, frames=frames,
                                         progress=False)
                    r = evaluate_folder(folder, det)
                    d_found += r["detected"]
                    d_possible += r["possible"]
                    fp += r["fp_per_frame"] * r["frames"]
                    n += r["frames"]
                out[name] = {"detected": d_found, "possible": d_possible,
                             "success": round(d_found / d_possible, 4) if d_possible else None,
                             "fp_per_frame": round(fp / n, 3) if n else None}
                found, possible = found + d_found, possible + d_possible
        out["pooled_success"] = round(found / possible, 4) if possible else None
    finally:
        cv2.setNumThreads(threads)
    return out


BENCHMARKS = {"render_unet_detection": unet_on_renders}

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seeds", default="4242")
    a = ap.parse_args()
    print(json.dumps(unet_on_renders(a.frames, tuple(int(s) for s in a.seeds.split(","))), indent=2))

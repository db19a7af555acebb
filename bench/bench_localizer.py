"""Benchmark: per-frame localizer time (PnP + filter) on synthetic PPA1-like correspondences.

    .venv/bin/python -m bench.bench_localizer [--frames 200] [--out bench/localizer.json]

Reports median and p95 per stage [ms] for module centres (CNN methods) and corners (edge
method), both filters, and the ratio to the 33 ms camera frame period (30 fps). The detector
is not included (see the detector benchmarks); `run()` returns the same dict for bench.run.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

FRAME_PERIOD_MS = 1000.0 / 30.0


def run(frames: int = 200, seed: int = 0) -> dict:
    from inspector.camera import h20t_wide_1080p, project_points
    from inspector.estimation.localizer import Correspondences, Localizer, LocalizerParams, TelemetrySample
    from inspector.evaluation import stage_stats_ms
    from inspector.geo import enu_to_ned
    from inspector.plant import LayoutSpec, generate_layout
    from inspector.camera import look_at

    plant = generate_layout(LayoutSpec(benches_cols=((26, 26, 25), (26, 26, 25))), "bench", (14.0, 50.0, 300.0))

    def row_view(plant, along_m: float, standoff_m: float, height_m: float = 6.0):
        target = plant.centers_m[plant.row_modules(0)[0]] + plant.row_axis(0) * along_m
        n = plant.row_normal(0)
        flat = np.array([n[0], n[1], 0.0]) / np.linalg.norm(n[:2])
        return look_at(target + flat * standoff_m + np.array([0.0, 0.0, height_m]), target)
    cam = h20t_wide_1080p()
    rng = np.random.default_rng(seed)
    out: dict = {"frame_period_ms": FRAME_PERIOD_MS, "cases": {}}
    for kind in ("centres", "corners"):
        for filt in ("paper", "ekf"):
            loc = Localizer(plant, cam, LocalizerParams(filter=filt))
            timings, n_pts = [], []
            for k in range(frames):
                t = k / 3.0
                pose = row_view(plant, along_m=5.0 + 0.33 * k % 60.0, standoff_m=12.0)
                idx = plant.modules_in_frustum(cam, pose, margin_px=2.0)
                pts = plant.corners_m[idx].reshape(-1, 3) if kind == "corners" else plant.centers_m[idx]
                ids = tuple(plant.ids[i] for i in idx for _ in range(4 if kind == "corners" else 1))
                px, _ = project_points(cam, pose, pts)
                px += rng.normal(0.0, 0.5, px.shape)
                lon, lat, h = plant.frame.to_geodetic(pose.position_m + 1.0)
                vn, ve, vd = enu_to_ned(plant.row_axis(0))
                est = loc.process(k, t, Correspondences(ids, px, pts),
                                  TelemetrySample(t, float(lat), float(lon), float(h), vn, ve, vd))
                timings.append(est.timings_ms)
                n_pts.append(est.n_points)
            st = stage_stats_ms(timings)
            out["cases"][f"{kind}/{filt}"] = {"points_median": float(np.median(n_pts)), "stage_ms": st,
                                              "total_median_over_frame_period": st["total"]["median"] / FRAME_PERIOD_MS}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    res = run(a.frames)
    text = json.dumps(res, indent=2)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text)
    for name, c in res["cases"].items():
        s = c["stage_ms"]
        print(f"{name:16s} pts {c['points_median']:5.0f}  pnp {s['pnp']['median']:6.2f}/{s['pnp']['p95']:6.2f} ms  "
              f"filter {s['filter']['median']:5.2f}/{s['filter']['p95']:5.2f} ms  total {s['total']['median']:6.2f}/"
              f"{s['total']['p95']:6.2f} ms  = {c['total_median_over_frame_period']:.3f} x 33 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())

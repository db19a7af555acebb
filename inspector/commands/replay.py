"""`inspector replay FLIGHT --detector unet|yolo|edge|truth [--fps F] [--crop 0.2] [--out RUN]
[--filter paper|ekf] [--unet-width W|auto]`: run the localization pipeline offline on a flight folder.

Writes a run folder (DESIGN.md): detections.jsonl (module ids, track ids, gaps, bench_end and
the localizer's per-frame diagnostics), poses.csv (kalman and pnp rows), telemetry.csv,
events.log, config.toml (resolved) and run.json (with the flight path, so `inspector eval RUN`
finds the truth). The pipeline itself is `inspector.replay`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _unet_width(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer or auto") from None


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("flight", type=Path, help="flight folder (DESIGN.md)")
    parser.add_argument("--detector", default="unet", choices=["unet", "yolo", "edge", "truth"],
                        help="module detector (truth = truth/visible.csv quads of a simulated flight)")
    parser.add_argument("--fps", type=float, default=None, help="processing rate [1/s] (default: every frame)")
    parser.add_argument("--crop", type=float, default=0.0,
                        help="cut this fraction of the width on each side (paper's PPA2 narrow: 0.2)")
    parser.add_argument("--filter", default="paper", choices=["paper", "ekf"], help="pose filter")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<utc>-replay-<flight>)")
    parser.add_argument("--config", type=Path, default=None,
                        help="mission TOML whose detector/structure/tracking/localization sections are used")
    parser.add_argument("--row", type=int, default=None, help="inspected row (default: flight.toml inspected_row)")
    parser.add_argument("--max-frames", type=int, default=None, help="stop after N processed frames")
    parser.add_argument("--weights", type=Path, default=None, help="weights folder with manifest.toml")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    parser.add_argument("--unet-width", type=_unet_width, default=None, metavar="W|auto",
                        help="U-Net input width [px] (multiple of 16; 480 = training size) or auto "
                             "(from the module size seen from the flight's typical GNSS position); "
                             "default: the config's detector.unet_input_width")
    parser.add_argument("--truth-noise-px", type=float, default=0.0, help="truth detector: corner noise sigma [px]")
    parser.add_argument("--truth-drop", type=float, default=0.0, help="truth detector: drop probability [-]")
    parser.add_argument("--truth-fp", type=float, default=0.0, help="truth detector: false positives per frame [-]")
    parser.add_argument("--seed", type=int, default=0, help="seed of the truth detector's degradations")
    parser.add_argument("--eval", action="store_true", help="score the run right away (inspector eval)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from inspector.record import read_flight
    from inspector.replay import ReplayOptions, replay_flight
    from inspector.runfolder import new_run_dir

    opts = ReplayOptions(detector=args.detector, fps=args.fps, crop=args.crop, filter=args.filter, row=args.row,
                         max_frames=args.max_frames, truth_noise_px=args.truth_noise_px,
                         truth_drop_rate=args.truth_drop, truth_fp_per_frame=args.truth_fp, truth_seed=args.seed,
                         config=args.config, weights_dir=args.weights, threads=args.threads,
                         unet_width=args.unet_width)
    out = args.out
    if out is None:
        name = read_flight(args.flight, truth=False).name
        out = new_run_dir(Path("runs"), f"replay-{name}-{args.detector}")
    s = replay_flight(args.flight, out, opts, progress=not args.no_progress)
    print(f"wrote run folder {s.run_dir}: {s.frames_processed}/{s.frames_total} frames, PnP in {s.pnp_frames}, "
          f"visual lock in {s.locked_frames}, {s.wall_s:.1f} s (pipeline median {s.pipeline_ms_median:.1f} ms/frame)")
    if args.eval:
        from inspector.commands import eval as ev

        ns = argparse.Namespace(run=Path(s.run_dir), flight=None, th_d=10.0, gap_tol_px=25.0, no_plots=False,
                                matrix=False)
        return ev.run(ns)
    return 0

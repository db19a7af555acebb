"""`inspector dataset make NAME --out DIR [--seed S] [--frames N] [--count N]`: synthetic data.

NAME: ppa1, ppa2, ppb, heldout (paper-like flight folders with truth, DESIGN.md) or train
(domain-randomised detector training images with instance and row-area masks,
docs/datasets.md). The renderer lives in `sitl/` and is imported only when the command runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from inspector.errors import InspectorError

NAMES = ("ppa1", "ppa2", "ppb", "heldout", "train")
# thermal replicas and thermal training set (sitl/dataset_thermal.py, docs/thermal.md)
THERMAL_NAMES = ("ppa1-thermal", "ppa2-thermal", "ppb-thermal", "train-thermal")
NAMES = NAMES + THERMAL_NAMES


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    mk = sub.add_parser("make", help="render a dataset", description="render a synthetic dataset")
    mk.add_argument("name", help=f"dataset name: one of {', '.join(NAMES)}")
    mk.add_argument("--out", type=Path, required=True, help="output folder")
    mk.add_argument("--seed", type=int, default=None, help="seed (default: the dataset's own; train: 0)")
    mk.add_argument("--frames", type=int, default=None, help="render only the first N frames of a flight")
    mk.add_argument("--count", type=int, default=200, help="train: number of images (default 200)")
    mk.add_argument("--size", default="960x540", help="train: image size WxH (default 960x540)")
    mk.add_argument("--overwrite", action="store_true", help="replace an existing flight folder")
    mk.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "action", None) != "make":
        raise InspectorError("usage: inspector dataset make NAME --out DIR (NAME: " + ", ".join(NAMES) + ")")
    if args.name not in NAMES:
        raise InspectorError(f"unknown dataset {args.name!r}; valid names: {', '.join(NAMES)}")
    progress = not args.no_progress
    if args.name in THERMAL_NAMES:
        return _run_thermal(args, progress)
    from sitl import dataset

    if args.name == "train":
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
            if w < 32 or h < 32:
                raise ValueError
        except ValueError:
            raise InspectorError(f"--size = {args.size!r} must be WxH with both >= 32, e.g. 960x540") from None
        out = dataset.make_train_set(args.out, args.count, 0 if args.seed is None else args.seed, (w, h),
                                     progress=progress)
        print(f"wrote {args.count} training images to {out}")
        return 0
    if args.frames is not None and args.frames < 1:
        raise InspectorError(f"--frames = {args.frames} must be >= 1")
    out = dataset.make_flight(args.name, args.out, args.seed, args.frames, overwrite=args.overwrite, progress=progress)
    print(f"wrote flight folder {out}")
    return 0


def _run_thermal(args: argparse.Namespace, progress: bool) -> int:
    from sitl import dataset_thermal

    if args.name == "train-thermal":
        size = (640, 512) if args.size == "960x540" else None
        if size is None:
            try:
                size = tuple(int(v) for v in args.size.lower().split("x"))
                if len(size) != 2 or min(size) < 32:
                    raise ValueError
            except ValueError:
                raise InspectorError(f"--size = {args.size!r} must be WxH with both >= 32, e.g. 640x512") from None
        out = dataset_thermal.make_thermal_train_set(args.out, args.count, 0 if args.seed is None else args.seed,
                                                     size, progress=progress)
        print(f"wrote {args.count} thermal training images to {out}")
        return 0
    if args.frames is not None and args.frames < 1:
        raise InspectorError(f"--frames = {args.frames} must be >= 1")
    out = dataset_thermal.make_thermal_flight(args.name, args.out, args.seed, args.frames, overwrite=args.overwrite,
                                              progress=progress)
    print(f"wrote thermal flight folder {out}")
    return 0

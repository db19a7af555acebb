"""`inspector train unet|preseg|yolo --data DIR --out weights/ [--epochs N] [--seed S]`.

Trains a detector network from scratch on a training folder (``inspector dataset make train``
or user-annotated images in the same format, see :mod:`inspector.train.data`), exports ONNX
into ``--out``, validates it through the runtime detector and writes/updates
``--out/manifest.toml`` (file, sha256, input size, command, seed, data, epochs, metrics).

Needs the `train` extra (CPU torch: ``pip install torch==2.13.0``).
"""

from __future__ import annotations

import argparse
import importlib.util
import shlex
import sys
from pathlib import Path

from inspector.errors import InspectorError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("kind", choices=["unet", "preseg", "yolo"], help="which network")
    parser.add_argument("--data", type=Path, help="training folder (images/, masks/, rows/, index.csv)")
    parser.add_argument("--out", type=Path, default=Path("weights"), help="output folder (manifest.toml there)")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the machine may be shared)")
    parser.add_argument("--crop", default="256x144",
                        help="random training crops WxH of the network input (unet 480x272, preseg 400x240), or 'none'")
    parser.add_argument("--out-stride", type=int, choices=[1, 2], default=2,
                        help="unet: 1 = full-resolution mask (sub-pixel head), 2 = half resolution")
    parser.add_argument("--erode-px", type=float, default=None,
                        help="label erosion per side at content resolution [px] (default unet 2, preseg 0; "
                             "with --erode-frac its minimum)")
    parser.add_argument("--erode-frac", type=float, default=0.0,
                        help="label erosion per side as a fraction of each module's width (0 = fixed --erode-px)")
    parser.add_argument("--far-weight", type=float, default=1.0,
                        help="sampling weight of training views from >= 18 m (index.csv distance_m)")
    parser.add_argument("--content", default=None,
                        help="unet: network content size WxH (default 480x270, the 16:9 RGB frame; "
                             "thermal 640x512 frames: 480x384); the input pads each side to a multiple of 16")
    parser.add_argument("--max-images", type=int, default=None, help="use at most this many images")
    parser.add_argument("--data-note", default="", help="free text describing the data for the manifest")
    parser.add_argument("--synthetic", type=int, default=0,
                        help="no --data: draw this many cv2 scenes first (development only)")


def run(args: argparse.Namespace) -> int:
    if args.kind == "yolo":
        raise InspectorError(
            "inspector train yolo is not implemented: YOLOv8n-seg training needs Ultralytics "
            "(AGPL; `pip install --no-deps ultralytics` after CPU torch) and many CPU hours from "
            "scratch; the runtime accepts any Ultralytics-exported YOLOv8-seg ONNX via "
            "weights/manifest.toml (see weights/MODEL_CARD.md)")
    if not 0.0 <= args.erode_frac < 0.4:
        raise InspectorError(f"--erode-frac {args.erode_frac} must be in [0, 0.4)")
    if args.far_weight <= 0 or (args.erode_px is not None and args.erode_px < 0):
        raise InspectorError(f"--far-weight {args.far_weight} must be > 0 and --erode-px {args.erode_px} >= 0")
    if args.kind == "preseg" and args.out_stride != 2:
        raise InspectorError("--out-stride 1 is for unet only (the row-area mask needs no full resolution)")
    if args.epochs < 1 or args.batch < 1 or args.threads < 1:
        raise InspectorError(f"--epochs {args.epochs}, --batch {args.batch}, --threads {args.threads} must be >= 1")
    content = None
    if args.content is not None:
        try:
            content = tuple(int(v) for v in str(args.content).lower().split("x"))
            if len(content) != 2 or min(content) < 32 or max(content) > 1920:
                raise ValueError
        except ValueError:
            raise InspectorError(f"--content {args.content!r}: expected WxH with sides in [32, 1920] (e.g. 480x384)") from None
        if args.kind != "unet":
            raise InspectorError("--content is for unet only")
    crop = None
    if str(args.crop).lower() != "none":
        try:
            cw, ch = (int(v) for v in str(args.crop).lower().split("x"))
        except ValueError:
            raise InspectorError(f"--crop {args.crop!r}: expected WxH (e.g. 256x144) or none") from None
        iw, ih = (480, 272) if args.kind == "unet" else (400, 240)
        if content is not None:
            iw, ih = -(-content[0] // 16) * 16, -(-content[1] // 16) * 16
        if cw % 16 or ch % 16 or not (16 <= cw <= iw and 16 <= ch <= ih):
            raise InspectorError(f"--crop {args.crop}: W and H must be multiples of 16 within {iw}x{ih}")
        crop = (cw, ch)
    # the arguments first (a bad one is named even without the extra), then the environment
    if importlib.util.find_spec("torch") is None:
        raise InspectorError("inspector train needs the `train` extra: pip install torch==2.13.0 "
                             "(CPU wheel; never an unpinned torch)")
    data = args.data
    if data is None:
        if args.synthetic <= 0:
            raise InspectorError("give --data DIR (or --synthetic N for a cv2-drawn development set)")
        from inspector.train.synthetic import make_synthetic_set

        data = make_synthetic_set(args.out / f"_synthetic_{args.seed}", args.synthetic, seed=args.seed)
    if not Path(data).is_dir():
        raise InspectorError(f"--data {data}: not a folder")

    from inspector.train.card import write_model_card, write_manifest
    from inspector.train.loop import TrainConfig, train_segmenter

    cfg = TrainConfig(kind=args.kind, epochs=args.epochs, batch=args.batch, lr=args.lr, seed=args.seed,
                      threads=args.threads, max_images=args.max_images, crop_wh=crop,
                      out_stride=args.out_stride, erode_frac=args.erode_frac, erode_px=args.erode_px,
                      far_weight=args.far_weight, content_wh=content)
    command = "inspector " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["train"] \
        else f"inspector train {args.kind} --data {data} --out {args.out} --epochs {args.epochs} --seed {args.seed}"
    result = train_segmenter(data, args.out, cfg, command)
    note = args.data_note or f"{data}"
    write_manifest(args.out, result, note)
    write_model_card(args.out)
    m = result["metrics"]
    print(f"wrote {result['onnx']} and {args.out / 'manifest.toml'}: "
          + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items()))
    return 0

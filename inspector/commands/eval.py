"""`inspector eval RUN [--flight FLIGHT]`: score a run folder against the flight's truth.

Reads the run's poses.csv and detections.jsonl (DESIGN.md) and, from the flight folder
(`--flight`, else `run.json` key "flight"), truth/poses.csv, truth/visible.csv,
truth/gaps.csv and camera.json. Writes metrics.json (fields in docs/localization.md),
metrics.md and trajectory plots (trajectory_xy.png, trajectory_z.png) into the run folder.
Per-frame localizer diagnostics are read from the optional "localization" object of each
detections.jsonl line: {"status", "eps_r_px", "eps_d_m", "th_r_px", "w_pnp", "timings_ms"}.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from inspector.errors import FlightFolderError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", type=Path, nargs="?", default=None,
                        help="run folder (poses.csv, detections.jsonl); omit with --matrix")
    parser.add_argument("--flight", type=Path, default=None, help="flight folder with truth/ (default: run.json 'flight')")
    parser.add_argument("--th-d", type=float, default=10.0, help="distance threshold th_d for the eps_d column [m]")
    parser.add_argument("--gap-tol-px", type=float, default=25.0, help="gap match tolerance [px]")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG trajectory plots")
    mx = parser.add_argument_group("matrix (inspector eval --matrix): every dataset x detector, the paper's tables")
    mx.add_argument("--matrix", action="store_true", help="run the evaluation matrix (inspector.matrix)")
    mx.add_argument("--out", type=Path, default=Path("runs/matrix"), help="matrix report folder (default runs/matrix)")
    mx.add_argument("--frames", type=int, default=None, help="only the first N frames of every replica")
    mx.add_argument("--cache", type=Path, default=Path("data/replicas"),
                    help="folder of the rendered replicas, reused between runs (default data/replicas)")
    mx.add_argument("--datasets", default="ppa1,ppa2,ppb,heldout", help="comma-separated datasets")
    mx.add_argument("--detectors", default="edge,unet,yolo,truth",
                    help="comma-separated detectors (unet/yolo are skipped without verified weights)")
    mx.add_argument("--filters", default="paper", help="comma-separated filters, the first is the main one (paper,ekf)")
    mx.add_argument("--weights", type=Path, default=None, help="weights folder with manifest.toml")
    mx.add_argument("--no-progress", action="store_true", help="no progress bars")


def _read_csv(path: Path) -> list[dict]:
    try:
        with open(path, newline="") as fh:
            return list(csv.DictReader(fh))
    except FileNotFoundError:
        raise FlightFolderError(f"{path}: file not found") from None


def read_truth_poses(flight: Path):
    import numpy as np

    from inspector.types import matrix_from_quat_wxyz

    p, r = {}, {}
    for row in _read_csv(flight / "truth" / "poses.csv"):
        try:
            f = int(row["frame"])
            p[f] = np.array([float(row["x_m"]), float(row["y_m"]), float(row["z_m"])])
            r[f] = matrix_from_quat_wxyz([float(row[k]) for k in ("qw", "qx", "qy", "qz")])
        except (KeyError, ValueError) as e:
            raise FlightFolderError(f"{flight / 'truth' / 'poses.csv'}: bad row {row}: {e}") from None
    return p, r


def read_run_poses(run: Path):
    import numpy as np

    from inspector.types import matrix_from_quat_wxyz

    out = {"kalman": ({}, {}), "pnp": ({}, {})}
    eps = {}
    for row in _read_csv(run / "poses.csv"):
        src = row.get("source", "")
        if src not in out:
            continue
        f = int(row["frame"])
        out[src][0][f] = np.array([float(row["x_m"]), float(row["y_m"]), float(row["z_m"])])
        out[src][1][f] = matrix_from_quat_wxyz([float(row[k]) for k in ("qw", "qx", "qy", "qz")])
        if src == "pnp":
            eps[f] = float(row.get("eps_r_px") or "nan")
    return out, eps


def read_detections(run: Path):
    import numpy as np

    frames, quads, ids, gaps, loc = [], {}, {}, {}, {}
    path = run / "detections.jsonl"
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise FlightFolderError(f"{path}: file not found") from None
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            f = int(d["frame"])
        except (json.JSONDecodeError, KeyError, ValueError) as e:
            raise FlightFolderError(f"{path}: line {k + 1}: {e}") from None
        frames.append(f)
        mods = d.get("modules", [])
        quads[f] = np.array([m["corners_px"] for m in mods], float).reshape(-1, 4, 2)
        # a sim/fly frame whose ids wait for the row check is not associated yet (DESIGN.md: null)
        ids[f] = [None if d.get("ids_provisional") else m.get("module_id") for m in mods]
        gaps[f] = np.array([[g["u_px"], g["v_px"]] for g in d.get("gaps", [])], float).reshape(-1, 2)
        lo = dict(d.get("localization", {}))
        lo.setdefault("timings_ms", {})
        lo["timings_ms"] = {**{f"det_{a}": b for a, b in d.get("timings_ms", {}).items()}, **lo["timings_ms"]}
        loc[f] = lo
    return frames, quads, ids, gaps, loc


def read_truth_visible(flight: Path):
    import numpy as np

    quads: dict[int, list] = {}
    ids: dict[int, list] = {}
    for row in _read_csv(flight / "truth" / "visible.csv"):
        f = int(row["frame"])
        q = [[float(row[f"u{i}"]), float(row[f"v{i}"])] for i in range(4)]
        quads.setdefault(f, []).append(q)
        ids.setdefault(f, []).append(row["module_id"])
    return {f: np.array(v, float) for f, v in quads.items()}, ids


def read_truth_gaps(flight: Path):
    import numpy as np

    path = flight / "truth" / "gaps.csv"
    if not path.exists():
        return None
    g: dict[int, list] = {}
    for row in _read_csv(path):
        g.setdefault(int(row["frame"]), []).append([float(row["u_px"]), float(row["v_px"])])
    return {f: np.array(v, float) for f, v in g.items()}


def read_run_roi(run: Path):
    """run.json `roi_px` (x0, y0, x1, y1; x1/y1 exclusive) of a cropped replay, or None."""
    try:
        roi = json.loads((run / "run.json").read_text()).get("roi_px")
    except (FileNotFoundError, json.JSONDecodeError, AttributeError):
        return None
    return None if not roi else tuple(float(v) for v in roi)


def _inside(pts, roi):
    """Mask of points (..., 2) inside roi (x0 <= u <= x1 - 1, y0 <= v <= y1 - 1); all of a quad's axis."""
    import numpy as np

    p = np.asarray(pts, float)
    x0, y0, x1, y1 = roi
    ok = (p[..., 0] >= x0) & (p[..., 0] <= x1 - 1) & (p[..., 1] >= y0) & (p[..., 1] <= y1 - 1)
    return ok.all(axis=-1) if p.ndim == 3 else ok


def restrict_to_roi(quads: dict, ids: dict, roi):
    """Truth quads / ids of every frame kept only when the quad is fully inside `roi`."""
    oq, oi = {}, {}
    for f, q in quads.items():
        m = _inside(q, roi)
        oq[f] = q[m]
        oi[f] = [i for i, k in zip(ids.get(f, []), m) if k]
    return oq, oi


def evaluate_run(run: Path, flight: Path, th_d_m: float = 10.0, gap_tol_px: float = 25.0) -> dict:
    """metrics.json document for `run` scored against `flight`'s truth."""
    import numpy as np

    from inspector.camera import CameraModel
    from inspector.evaluation import (compute_metrics, orientation_errors_deg, position_errors_m,
                                      score_detections, score_gaps, stage_stats_ms, summarize_pnp)

    cam = CameraModel.load(flight / "camera.json")
    frames, dq, dids, dgaps, loc = read_detections(run)
    poses, eps_csv = read_run_poses(run)
    tp, tr = read_truth_poses(flight)
    det = None
    if (flight / "truth" / "visible.csv").exists():
        tq, tids = read_truth_visible(flight)
        det = score_detections(frames, dq, tq, cam.width, cam.height, det_ids=dids, truth_ids=tids)
    tg = read_truth_gaps(flight)
    roi = read_run_roi(run)
    if roi is not None:
        # narrow-crop replay (run.json roi_px): only what is fully inside the band was possible
        if det is not None:
            tq, tids = restrict_to_roi(tq, tids, roi)
            det = score_detections(frames, dq, tq, cam.width, cam.height, det_ids=dids, truth_ids=tids)
        if tg is not None:
            tg = {f: g[_inside(g, roi)] for f, g in tg.items()}
    gaps = score_gaps(frames, dgaps, tg, gap_tol_px) if tg is not None else None
    nan = float("nan")
    eps_r = [float(loc[f].get("eps_r_px", eps_csv.get(f, nan)) or nan) for f in frames]
    th_r = [float(loc[f].get("th_r_px", nan) or nan) for f in frames]
    eps_d = [float(loc[f].get("eps_d_m", nan) or nan) for f in frames]
    pnp = summarize_pnp(eps_r, th_r, eps_d, th_d_m)
    kp, kr = poses["kalman"]
    pp, _ = poses["pnp"]
    m = compute_metrics(detection=det, gaps=gaps, pnp=pnp, kalman_err_m=position_errors_m(kp, tp),
                        pnp_err_m=position_errors_m(pp, tp), orientation_err_deg=orientation_errors_deg(kr, tr),
                        stage_ms=stage_stats_ms([loc[f]["timings_ms"] for f in frames]))
    m["run"] = str(run)
    m["flight"] = str(flight)
    return m


def metrics_markdown(m: dict) -> str:
    def f(v, fmt="{:.3f}"):
        return "n/a" if v is None or (isinstance(v, float) and v != v) else fmt.format(v)

    lines = [f"# Evaluation of {m.get('run', '')}", "", "| metric | value |", "|---|---|"]
    for k in ("modules_success", "false_positives_per_frame", "association_id_accuracy", "gaps_success",
              "pnp_valid", "median_eps_r_px", "eps_r_below_th_r", "eps_d_below_th_d", "mean_eps_d_m",
              "pnp_mean_err_m", "kalman_mean_err_m", "kalman_p90_err_m", "orientation_mean_err_deg"):
        lines.append(f"| {k} | {f(m.get(k))} |")
    lines += ["", "| stage | median ms | p95 ms |", "|---|---|---|"]
    for k, v in m.get("stage_ms", {}).items():
        lines.append(f"| {k} | {f(v['median'], '{:.2f}')} | {f(v['p95'], '{:.2f}')} |")
    return "\n".join(lines) + "\n"


def plot_trajectories(run: Path, flight: Path) -> list[Path]:
    """trajectory_xy.png and trajectory_z.png: truth, Kalman, PnP coloured by eps_r."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    poses, eps = read_run_poses(run)
    tp, _ = read_truth_poses(flight)
    out = []
    for name, axes in (("xy", (0, 1)), ("z", (None, 2))):
        fig, ax = plt.subplots(figsize=(8, 5))
        for label, dct, style in (("truth", tp, "k-"), ("kalman", poses["kalman"][0], "b-")):
            fs = sorted(dct)
            if fs:
                a = np.array([dct[f] for f in fs])
                x = a[:, axes[0]] if axes[0] is not None else np.array(fs)
                ax.plot(x, a[:, axes[1]], style, label=label, lw=1.2)
        fs = sorted(poses["pnp"][0])
        if fs:
            a = np.array([poses["pnp"][0][f] for f in fs])
            x = a[:, axes[0]] if axes[0] is not None else np.array(fs)
            sc = ax.scatter(x, a[:, axes[1]], c=[eps.get(f, np.nan) for f in fs], s=8, cmap="viridis", label="PnP")
            fig.colorbar(sc, ax=ax, label="eps_r [px]")
        ax.set_xlabel("x [m]" if axes[0] is not None else "frame")
        ax.set_ylabel("y [m]" if name == "xy" else "z [m]")
        ax.legend()
        p = run / f"trajectory_{name}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        out.append(p)
    return out


def run(args) -> int:
    from inspector.evaluation import json_safe

    if getattr(args, "matrix", False):
        return run_matrix_command(args)
    runp: Path = args.run
    if runp is None:
        raise FlightFolderError("inspector eval: give a RUN folder, or --matrix")
    if not runp.is_dir():
        raise FlightFolderError(f"{runp}: run folder not found")
    flight = args.flight
    if flight is None:
        meta = runp / "run.json"
        try:
            flight = Path(json.loads(meta.read_text())["flight"])
        except (FileNotFoundError, KeyError, json.JSONDecodeError):
            raise FlightFolderError(f"{meta}: no 'flight' entry; pass --flight FLIGHT") from None
    m = evaluate_run(runp, flight, args.th_d, args.gap_tol_px)
    (runp / "metrics.json").write_text(json.dumps(json_safe(m), indent=2, allow_nan=False))
    (runp / "metrics.md").write_text(metrics_markdown(m))
    if not args.no_plots:
        plot_trajectories(runp, flight)
    print(metrics_markdown(m))
    return 0


def run_matrix_command(args) -> int:
    """`inspector eval --matrix`: see inspector.matrix."""
    import sys

    from inspector.matrix import MatrixSpec, run_matrix

    def split(v: str) -> tuple[str, ...]:
        return tuple(x.strip() for x in str(v).split(",") if x.strip())

    if args.run is not None:
        raise FlightFolderError("inspector eval --matrix takes no RUN folder (it writes its own under --out)")
    spec = MatrixSpec(out_dir=args.out, cache_dir=args.cache, datasets=split(args.datasets),
                      detectors=split(args.detectors), frames=args.frames, filters=split(args.filters),
                      plots=not args.no_plots, weights_dir=args.weights)
    command = "inspector " + " ".join(sys.argv[1:]) if sys.argv and "eval" in sys.argv else "inspector eval --matrix"
    md = run_matrix(spec, command=command, progress=not args.no_progress)
    print(md.read_text())
    print(f"wrote {md} and {md.with_suffix('.json')}")
    return 0

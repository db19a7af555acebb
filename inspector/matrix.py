"""The evaluation matrix: every dataset x detector replayed and scored into the paper's tables.

`inspector eval --matrix [--out DIR] [--frames N]` (see `inspector.commands.eval`):

1. generates (or reuses) the dataset replicas `ppa1`, `ppa2`, `ppb` and the held-out set into a
   cache folder (`sitl.dataset.make_flight`; a cached folder is reused when its flight.toml says
   it was made with the same frame count and its frames.csv is complete);
2. replays each dataset with each detector whose weights verify (`edge` always, `truth` as the
   upper bound) -- plus, for PPA2, the paper's narrow-crop variant (20 % cut on each side) and
   the 5 fps pass -- into `OUT/runs/<dataset>[-variant]-<detector>[-<filter>]/`, and scores each
   run with `inspector.commands.eval.evaluate_run` (metrics.json in every run folder);
3. writes `OUT/report.md` + `OUT/report.json` with the paper's Table 2 (module and gap
   detection success, PPA2 narrow included), Table 4 (H-Alt: valid PnP, median eps_r,
   eps_r < th_r, eps_d < th_d, mean eps_d), Table 5 (against truth: mean PnP error, mean and P90
   Kalman error, orientation error), Table 6 (per-stage times), the PPA2 5 fps pass and the held-out
   set (reported separately), and trajectory figures like the paper's (GNSS, PnP coloured by
   eps_r, Kalman, truth; XY and Z) in `OUT/figures/`.

Table 6 groups the per-frame stage times the way the paper does: "CNN segmentation" = the
network's pre-processing + inference (for the edge method: the optional pre-segmentation),
"traditional CV" = the detector's remaining (post-processing / edge pipeline) stages +
structure + anchors, "tracking" = LK tracking + id association, "PnP" = EPnP + filter, "total"
= the localizer's total including the detector. Means over frames, as the paper's "average
computation times"; medians next to them.

The matrix knows nothing about the simulator beyond `sitl.dataset.make_flight` (imported only
when a replica must be rendered).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import platform
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from inspector.errors import ConfigError

DATASETS = ("ppa1", "ppa2", "ppb", "heldout")
DETECTORS = ("edge", "unet", "yolo", "truth")
LABELS = {"ppa1": "PPA1", "ppa2": "PPA2", "ppb": "PPB", "heldout": "held-out", "edge": "Edge", "unet": "U-Net",
          "yolo": "YOLO", "truth": "truth quads"}

# The paper's numbers (Kozak et al.), for the report's side-by-side columns.
PAPER_TABLE2 = {  # detector -> (dataset column) -> (modules, gaps) [%]
    "edge": {"ppa1": (99.7, 64.7), "ppa2": (74.3, 60.0), "ppa2-narrow": (84.5, 74.4), "ppb": (96.1, 68.0)},
    "unet": {"ppa1": (98.0, 83.7), "ppa2": (89.5, 84.0), "ppa2-narrow": (97.2, 94.1), "ppb": (100.0, 97.0)},
    "yolo": {"ppa1": (100.0, 92.4), "ppa2": (93.5, 84.8), "ppa2-narrow": (98.3, 97.1), "ppb": (85.8, 66.3)},
}
PAPER_TABLE4 = {  # (dataset, detector) -> valid PnP %, median eps_r px, eps_r<th_r %, eps_d<th_d %, mean eps_d m
    ("ppa1", "edge"): (100, 0.33, 98.5, 98.5, 0.20), ("ppa1", "unet"): (100, 0.55, 93.6, 93.6, 0.37),
    ("ppa1", "yolo"): (100, 0.68, 93.9, 93.9, 0.39), ("ppa2", "edge"): (99.1, 0.49, 98.9, 98.9, 1.03),
    ("ppa2", "unet"): (100, 0.41, 93.4, 93.4, 1.16), ("ppa2", "yolo"): (100, 0.43, 93.5, 93.5, 1.10),
    ("ppb", "edge"): (100, 1.45, 100, 100, 0.29), ("ppb", "unet"): (100, 1.64, 100, 100, 0.35),
    ("ppb", "yolo"): (98.4, 1.74, 92.6, 92.6, 0.38),
}
PAPER_TABLE5 = {  # (dataset, detector) -> mean err PnP m, mean err Kalman m, P90 Kalman m (vs SfM)
    ("ppa1", "edge"): (1.01, 0.89, 1.15), ("ppa1", "unet"): (0.90, 0.77, 1.01), ("ppa1", "yolo"): (0.90, 0.76, 1.08),
    ("ppa2", "edge"): (1.19, 1.29, 1.72), ("ppa2", "unet"): (1.16, 0.95, 1.22), ("ppa2", "yolo"): (0.99, 0.88, 1.35),
    ("ppb", "edge"): (1.11, 0.85, 1.27), ("ppb", "unet"): (0.89, 0.68, 1.19), ("ppb", "yolo"): (0.95, 0.65, 1.20),
}
PAPER_TABLE6 = {  # detector -> CNN segmentation, traditional CV, tracking, PnP, total [ms] (i7-7700 CPU)
    "edge": (24, 34, 3, 5, 66), "unet": (39, 5, 3, 5, 52), "yolo": (112, 1, 3, 5, 121),
}
STAGE_GROUPS = ("cnn", "cv", "tracking", "pnp", "total")
STAGE_LABELS = {"cnn": "CNN segmentation", "cv": "traditional CV", "tracking": "tracking", "pnp": "PnP + filter",
                "total": "total"}


@dataclass(frozen=True, slots=True)
class MatrixSpec:
    """What the matrix runs.

    out_dir : report folder (runs/, figures/, report.md, report.json)
    cache_dir : dataset replicas, reused between matrix runs
    datasets, detectors : what to cross (detectors without verified weights are skipped)
    frames : render / replay only the first N frames of every flight (None = full flights)
    filters : pose filters; the first is the main one, the others are extra rows of Table 5
    narrow_datasets, narrow_crop : datasets replayed with the narrow crop (paper: PPA2, 0.2)
    low_fps_datasets, low_fps : datasets replayed at a reduced rate (paper: PPA2 at 5 fps)
    seed : replica seed override (None = each dataset's own)
    plots : write the PNG figures
    weights_dir : manifest folder (None = default weights/)
    """

    out_dir: Path
    cache_dir: Path
    datasets: tuple[str, ...] = DATASETS
    detectors: tuple[str, ...] = DETECTORS
    frames: int | None = None
    filters: tuple[str, ...] = ("paper",)
    narrow_datasets: tuple[str, ...] = ("ppa2",)
    narrow_crop: float = 0.2
    low_fps_datasets: tuple[str, ...] = ("ppa2",)
    low_fps: float = 5.0
    seed: int | None = None
    plots: bool = True
    weights_dir: Path | None = None

    def __post_init__(self) -> None:
        for d in self.datasets:
            if d not in DATASETS:
                raise ConfigError(f"matrix: dataset {d!r} is not one of {', '.join(DATASETS)}")
        for d in self.detectors:
            if d not in DETECTORS:
                raise ConfigError(f"matrix: detector {d!r} is not one of {', '.join(DETECTORS)}")
        for f in self.filters:
            if f not in ("paper", "ekf"):
                raise ConfigError(f"matrix: filter {f!r} is not 'paper' or 'ekf'")
        if not self.datasets or not self.detectors or not self.filters:
            raise ConfigError("matrix: datasets, detectors and filters must not be empty")
        if self.frames is not None and self.frames < 2:
            raise ConfigError(f"matrix: --frames {self.frames} must be >= 2")


@dataclass(frozen=True, slots=True)
class MatrixCase:
    """One replay of the matrix. variant: "full", "narrow" (crop) or "lowfps"."""

    dataset: str
    detector: str
    variant: str = "full"
    filter: str = "paper"

    @property
    def key(self) -> str:
        v = "" if self.variant == "full" else f"-{self.variant}"
        f = "" if self.filter == "paper" else f"-{self.filter}"
        return f"{self.dataset}{v}-{self.detector}{f}"


def plan_cases(spec: MatrixSpec, detectors: tuple[str, ...]) -> list[MatrixCase]:
    """The replays: every dataset x detector with the main filter, the narrow and low-fps
    variants where configured, and the extra filters on the full datasets."""
    main = spec.filters[0]
    cases = []
    for ds in spec.datasets:
        for det in detectors:
            cases.append(MatrixCase(ds, det, "full", main))
            if ds in spec.narrow_datasets:
                cases.append(MatrixCase(ds, det, "narrow", main))
            if ds in spec.low_fps_datasets:
                cases.append(MatrixCase(ds, det, "lowfps", main))
            for f in spec.filters[1:]:
                cases.append(MatrixCase(ds, det, "full", f))
    return cases


def available_detectors(requested: tuple[str, ...], weights_dir: Path | None = None) -> tuple[tuple[str, ...], dict]:
    """(detectors that can run, {skipped detector: reason}); unet/yolo need verified weights."""
    from inspector.replay import weights_available

    ok, skipped = [], {}
    for d in requested:
        if d in ("unet", "yolo"):
            good, info = weights_available(d, weights_dir)
            if not good:
                skipped[d] = info
                continue
        ok.append(d)
    return tuple(ok), skipped


def _complete(folder: Path, frames: int) -> bool:
    import tomllib

    try:
        meta = tomllib.loads((folder / "flight.toml").read_text())
        n = len((folder / "frames.csv").read_text().splitlines()) - 1
    except (OSError, ValueError):
        return False
    return int(meta.get("frames", -1)) == frames and n == frames and (folder / "truth" / "poses.csv").is_file()


def ensure_dataset(name: str, cache_dir: Path, frames: int | None, seed: int | None = None,
                   progress: bool = False) -> tuple[Path, bool]:
    """(flight folder, reused) of replica `name` in the cache (rendered when absent or incomplete)."""
    from sitl.dataset import DATASETS as DEFS
    from sitl.dataset import make_flight

    n = DEFS[name].n_frames if frames is None else min(int(frames), DEFS[name].n_frames)
    tag = f"{name}-f{n}" + ("" if seed is None else f"-s{seed}")
    folder = Path(cache_dir) / tag
    if _complete(folder, n):
        return folder, True
    make_flight(name, folder, seed=seed, frames=n, overwrite=True, progress=progress)
    return folder, False


# --------------------------------------------------------------------------- per-run numbers
def stage_groups_ms(run: Path) -> dict[str, dict[str, float]]:
    """Per-frame Table 6 groups -> {"mean", "median", "n"} [ms] from detections.jsonl."""
    from inspector.commands.eval import read_detections

    frames, _, _, _, loc = read_detections(run)
    groups: dict[str, list[float]] = {g: [] for g in STAGE_GROUPS}
    for f in frames:
        t = loc[f].get("timings_ms", {})
        det = {k[4:]: float(v) for k, v in t.items() if k.startswith("det_") and v is not None}
        det_total = det.get("total", sum(v for k, v in det.items() if k != "total"))
        cnn = det.get("pre", 0.0) + det.get("infer", 0.0) + det.get("preseg", 0.0)
        cv = max(det_total - cnn, 0.0) + float(t.get("structure", 0.0)) + float(t.get("anchors", 0.0))
        trk = float(t.get("tracking", 0.0)) + float(t.get("association", 0.0))
        pnp = float(t.get("pnp", 0.0)) + float(t.get("filter", 0.0))
        total = float(t.get("total", math.nan))
        for g, v in zip(STAGE_GROUPS, (cnn, cv, trk, pnp, total)):
            if math.isfinite(v):
                groups[g].append(v)
    return {g: {"mean": float(np.mean(v)) if v else math.nan, "median": float(np.median(v)) if v else math.nan,
                "n": len(v)} for g, v in groups.items()}


@dataclass
class CaseResult:
    case: MatrixCase
    run_dir: Path
    flight_dir: Path
    metrics: dict
    stages: dict
    wall_s: float
    error: str = ""


def run_case(case: MatrixCase, flight: Path, spec: MatrixSpec, progress: bool = False) -> CaseResult:
    """Replay + evaluate one case; metrics.json / metrics.md (+ plots) land in its run folder."""
    from inspector.commands.eval import evaluate_run, metrics_markdown, plot_trajectories
    from inspector.evaluation import json_safe
    from inspector.replay import ReplayOptions, replay_flight

    run = spec.out_dir / "runs" / case.key
    if run.exists():
        import shutil

        shutil.rmtree(run)
    opts = ReplayOptions(detector=case.detector, filter=case.filter,
                         crop=spec.narrow_crop if case.variant == "narrow" else 0.0,
                         fps=spec.low_fps if case.variant == "lowfps" else None, weights_dir=spec.weights_dir)
    t0 = time.perf_counter()
    replay_flight(flight, run, opts, progress=progress)
    m = evaluate_run(run, flight)
    (run / "metrics.json").write_text(json.dumps(json_safe(m), indent=2, allow_nan=False))
    (run / "metrics.md").write_text(metrics_markdown(m))
    if spec.plots:
        plot_trajectories(run, flight)
    return CaseResult(case, run, flight, m, stage_groups_ms(run), time.perf_counter() - t0)


# --------------------------------------------------------------------------- report
def _pct(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{100 * v:.1f}%"


def _num(v, fmt="{:.2f}") -> str:
    return "n/a" if v is None or not np.isfinite(v) else fmt.format(v)


def _paper(vals, i, fmt) -> str:
    return "" if vals is None else f" ({fmt.format(vals[i])})"


def _find(results: list[CaseResult], ds: str, det: str, variant: str = "full", filt: str | None = None):
    for r in results:
        c = r.case
        if c.dataset == ds and c.detector == det and c.variant == variant and (filt is None or c.filter == filt):
            return r
    return None


def table2(results, datasets, detectors, main_filter) -> list[str]:
    cols = []
    for ds in datasets:
        cols.append((ds, "full"))
        if any(r.case.dataset == ds and r.case.variant == "narrow" for r in results):
            cols.append((ds, "narrow"))
    head = "| method | " + " | ".join(f"{LABELS[d]}{' - narrow' if v == 'narrow' else ''} modules | gaps"
                                      for d, v in cols) + " |"
    lines = [head, "|---|" + "---|---|" * len(cols)]
    for det in detectors:
        cells = []
        for ds, v in cols:
            r = _find(results, ds, det, v, main_filter)
            p = PAPER_TABLE2.get(det, {}).get(ds + ("-narrow" if v == "narrow" else ""))
            if r is None:
                cells += ["n/a", "n/a"]
                continue
            m = r.metrics
            cells.append(_pct(m["modules_success"]) + ("" if p is None else f" ({p[0]:.1f}%)"))
            cells.append(_pct(m["gaps_success"]) + ("" if p is None else f" ({p[1]:.1f}%)"))
        lines.append(f"| {LABELS[det]} | " + " | ".join(cells) + " |")
    return lines


def table4(results, datasets, detectors, main_filter) -> list[str]:
    lines = ["| dataset | method | valid PnP | median eps_r [px] | eps_r < th_r | eps_d < th_d | mean eps_d [m] |",
             "|---|---|---|---|---|---|---|"]
    for ds in datasets:
        for det in detectors:
            r = _find(results, ds, det, "full", main_filter)
            if r is None:
                continue
            m, p = r.metrics, PAPER_TABLE4.get((ds, det))
            lines.append(f"| {LABELS[ds]} | {LABELS[det]} | {_pct(m['pnp_valid'])}{_paper(p, 0, '{:.1f}%')} | "
                         f"{_num(m['median_eps_r_px'])}{_paper(p, 1, '{:.2f}')} | "
                         f"{_pct(m['eps_r_below_th_r'])}{_paper(p, 2, '{:.1f}%')} | "
                         f"{_pct(m['eps_d_below_th_d'])}{_paper(p, 3, '{:.1f}%')} | "
                         f"{_num(m['mean_eps_d_m'])}{_paper(p, 4, '{:.2f}')} |")
    return lines


def table5(results, datasets, detectors, filters) -> list[str]:
    lines = ["| dataset | method | filter | mean err PnP [m] | mean err Kalman [m] | P90 err Kalman [m] | "
             "orientation err [deg] | association id accuracy |", "|---|---|---|---|---|---|---|---|"]
    for ds in datasets:
        for det in detectors:
            for f in filters:
                r = _find(results, ds, det, "full", f)
                if r is None:
                    continue
                m, p = r.metrics, PAPER_TABLE5.get((ds, det)) if f == filters[0] else None
                lines.append(f"| {LABELS[ds]} | {LABELS[det]} | {f} | {_num(m['pnp_mean_err_m'])}{_paper(p, 0, '{:.2f}')} | "
                             f"{_num(m['kalman_mean_err_m'])}{_paper(p, 1, '{:.2f}')} | "
                             f"{_num(m['kalman_p90_err_m'])}{_paper(p, 2, '{:.2f}')} | "
                             f"{_num(m['orientation_mean_err_deg'])} | {_pct(m['association_id_accuracy'])} |")
    return lines


def table6(results, detectors, main_filter) -> list[str]:
    lines = ["| stage | " + " | ".join(f"{LABELS[d]} mean / median" for d in detectors) + " |",
             "|---|" + "---|" * len(detectors)]
    for g in STAGE_GROUPS:
        cells = []
        for det in detectors:
            rs = [r for r in results if r.case.detector == det and r.case.variant == "full"
                  and r.case.filter == main_filter and r.stages[g]["n"]]
            if not rs:
                cells.append("n/a")
                continue
            w = np.array([r.stages[g]["n"] for r in rs], float)
            mean = float(np.sum(np.array([r.stages[g]["mean"] for r in rs]) * w) / w.sum())
            med = float(np.median([r.stages[g]["median"] for r in rs]))
            p = PAPER_TABLE6.get(det)
            cells.append(f"{mean:.1f} / {med:.1f}" + ("" if p is None else f" ({p[STAGE_GROUPS.index(g)]})"))
        lines.append(f"| {STAGE_LABELS[g]} | " + " | ".join(cells) + " |")
    return lines


def table_lowfps(results, datasets, detectors, main_filter, fps) -> list[str]:
    lines = [f"| dataset | method | rate | frames | valid PnP | mean err Kalman [m] | P90 err Kalman [m] | "
             "orientation err [deg] |", "|---|---|---|---|---|---|---|---|"]
    for ds in datasets:
        for det in detectors:
            for v, label in (("full", "flight rate"), ("lowfps", f"{fps:g} fps")):
                r = _find(results, ds, det, v, main_filter)
                if r is None or not any(x.case.dataset == ds and x.case.variant == "lowfps" for x in results):
                    continue
                m = r.metrics
                lines.append(f"| {LABELS[ds]} | {LABELS[det]} | {label} | {m['frames']} | {_pct(m['pnp_valid'])} | "
                             f"{_num(m['kalman_mean_err_m'])} | {_num(m['kalman_p90_err_m'])} | "
                             f"{_num(m['orientation_mean_err_deg'])} |")
    return lines


def _read_gnss(run: Path) -> dict[int, np.ndarray]:
    out = {}
    for line in (run / "detections.jsonl").read_text().splitlines():
        d = json.loads(line)
        g = d.get("gnss_m")
        if g and all(v is not None for v in g):
            out[int(d["frame"])] = np.asarray(g, float)
    return out


def dataset_figures(results: list[CaseResult], ds: str, variant: str, main_filter: str, fig_dir: Path) -> list[Path]:
    """Kalman of every detector with GNSS and truth (XY and Z over time), like the paper's
    Figure "H-Alt model. Kalman pose estimation for individual methods, with GNSS"."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from inspector.commands.eval import read_run_poses, read_truth_poses

    rs = [r for r in results if r.case.dataset == ds and r.case.variant == variant and r.case.filter == main_filter]
    if not rs:
        return []
    tp, _ = read_truth_poses(rs[0].flight_dir)
    gnss = _read_gnss(rs[0].run_dir)
    t_of = {}
    for line in (rs[0].run_dir / "detections.jsonl").read_text().splitlines():
        d = json.loads(line)
        t_of[int(d["frame"])] = float(d["t_s"])
    out = []
    tag = ds if variant == "full" else f"{ds}-{variant}"
    for name in ("xy", "z"):
        fig, ax = plt.subplots(figsize=(9, 5))

        def draw(dct, style, label, **kw):
            fs = sorted(f for f in dct if f in t_of)
            if not fs:
                return
            a = np.array([dct[f] for f in fs])
            if name == "xy":
                ax.plot(a[:, 0], a[:, 1], style, label=label, **kw)
            else:
                ax.plot([t_of[f] for f in fs], a[:, 2], style, label=label, **kw)

        draw(tp, "k-", "truth", lw=2.0)
        draw(gnss, "--", "GNSS", color="0.55", lw=1.0)
        for r in rs:
            poses, _ = read_run_poses(r.run_dir)
            draw(poses["kalman"][0], "-", f"Kalman {LABELS[r.case.detector]}", lw=1.0)
        ax.set_xlabel("x [m]" if name == "xy" else "t [s]")
        ax.set_ylabel("y [m]" if name == "xy" else "z [m]")
        if name == "xy":
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{LABELS[ds]}{'' if variant == 'full' else ' ' + variant}: Kalman per method, GNSS, truth "
                     "(model frame)")
        ax.legend(fontsize=8)
        p = fig_dir / f"{tag}_kalman_{name}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        out.append(p)
    return out


def machine_info() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return info


def write_report(spec: MatrixSpec, results: list[CaseResult], detectors: tuple[str, ...], skipped: dict,
                 datasets_info: dict, command: str, wall_s: float) -> Path:
    """report.md + report.json (+ figures) in spec.out_dir; returns the report.md path."""
    from inspector.evaluation import json_safe
    from inspector.runfolder import git_revision

    out = spec.out_dir
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    main = spec.filters[0]
    paper_sets = tuple(d for d in spec.datasets if d != "heldout")
    held = tuple(d for d in spec.datasets if d == "heldout")
    now = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    mi = machine_info()
    L = [f"# Evaluation matrix ({now})", "",
         f"Command: `{command}`  ", f"Git revision: `{git_revision()}`  ",
         f"Machine: {mi.get('cpu', '?')}, {mi['cpus']} CPUs, {mi['platform']} (shared by other jobs)  ",
         f"Matrix wall time: {wall_s:.0f} s  ",
         f"Main filter: `{main}`; extra filters: {', '.join(spec.filters[1:]) or 'none'}  ",
         "Paper values (Kozak et al.) in parentheses. The paper's Table 5 is against an SfM reconstruction; "
         "here it is against the simulator's exact truth with the H-Alt-like model (rigid offset removed, "
         "per-bench jitter kept).", "", "## Datasets", "",
         "| dataset | flight folder | frames replayed (of full) | reused |", "|---|---|---|---|"]
    for ds, inf in datasets_info.items():
        L.append(f"| {LABELS[ds]} | `{inf['path']}` | {inf['frames']} ({inf['frames_full']}) | {inf['reused']} |")
    if skipped:
        L += ["", "Skipped detectors: " + "; ".join(f"{LABELS[d]}: {why}" for d, why in skipped.items())]
    failed = [r for r in results if r.error]
    if failed:
        L += ["", "Failed replays: " + "; ".join(f"{r.case.key}: {r.error}" for r in failed)]
    ok = [r for r in results if not r.error]
    L += ["", "## Table 2: detection success (modules, bench gaps)", ""] + table2(ok, paper_sets, detectors, main)
    L += ["", "## Table 4: pose estimation, H-Alt-like model", ""] + table4(ok, paper_sets, detectors, main)
    L += ["", "## Table 5: against truth", ""] + table5(ok, paper_sets, detectors, spec.filters)
    L += ["", "## Table 6: per-stage times [ms] (mean / median over frames; paper's CPU mean in parentheses)", ""]
    L += table6(ok, detectors, main)
    low = [d for d in paper_sets if d in spec.low_fps_datasets]
    if low:
        L += ["", f"## {', '.join(LABELS[d] for d in low)} at {spec.low_fps:g} fps", ""]
        L += table_lowfps(ok, low, detectors, main, spec.low_fps)
    if held:
        L += ["", "## Held-out set (other plant, seeds, light and module types; never tuned on)", ""]
        L += table2(ok, held, detectors, main) + [""] + table4(ok, held, detectors, main) + [""]
        L += table5(ok, held, detectors, spec.filters)
    figs: list[Path] = []
    if spec.plots:
        for ds in spec.datasets:
            figs += dataset_figures(ok, ds, "full", main, fig_dir)
            if ds in spec.low_fps_datasets:
                figs += dataset_figures(ok, ds, "lowfps", main, fig_dir)
        L += ["", "## Figures", "", "Kalman per method with GNSS and truth (XY, and Z over time):", ""]
        L += [f"- `{p.relative_to(out)}`" for p in figs]
        L += ["", "Per run (truth, Kalman, PnP coloured by eps_r): `runs/<case>/trajectory_xy.png`, "
              "`trajectory_z.png`."]
    L += ["", "## Runs", "", "| case | frames | replay+eval wall [s] | run folder |", "|---|---|---|---|"]
    for r in results:
        L.append(f"| {r.case.key} | {r.metrics.get('frames', 'n/a') if r.metrics else 'n/a'} | {r.wall_s:.1f} | "
                 f"`{r.run_dir.relative_to(out) if r.run_dir.is_relative_to(out) else r.run_dir}` |")
    md = out / "report.md"
    md.write_text("\n".join(L) + "\n")
    doc = {"created_utc": now, "command": command, "git_revision": git_revision(), "machine": mi,
           "wall_s": wall_s, "filters": list(spec.filters), "datasets": datasets_info, "skipped_detectors": skipped,
           "cases": [{"key": r.case.key, "dataset": r.case.dataset, "detector": r.case.detector,
                      "variant": r.case.variant, "filter": r.case.filter, "run_dir": str(r.run_dir),
                      "error": r.error, "wall_s": r.wall_s, "metrics": r.metrics, "stage_groups_ms": r.stages}
                     for r in results],
           "figures": [str(p) for p in figs]}
    (out / "report.json").write_text(json.dumps(json_safe(doc), indent=2, allow_nan=False, default=str))
    return md


def run_matrix(spec: MatrixSpec, command: str = "inspector eval --matrix", progress: bool = False) -> Path:
    """Render/reuse the replicas, replay and score every case, write the report; returns report.md."""
    from sitl.dataset import DATASETS as DEFS

    t0 = time.perf_counter()
    spec.out_dir.mkdir(parents=True, exist_ok=True)
    detectors, skipped = available_detectors(spec.detectors, spec.weights_dir)
    if not detectors:
        raise ConfigError("matrix: no detector can run (" + "; ".join(f"{d}: {w}" for d, w in skipped.items()) + ")")
    flights, info = {}, {}
    for ds in spec.datasets:
        path, reused = ensure_dataset(ds, spec.cache_dir, spec.frames, spec.seed, progress)
        flights[ds] = path
        n = DEFS[ds].n_frames if spec.frames is None else min(spec.frames, DEFS[ds].n_frames)
        info[ds] = {"path": str(path), "frames": n, "frames_full": DEFS[ds].n_frames, "reused": reused}
    results: list[CaseResult] = []
    for case in plan_cases(spec, detectors):
        try:
            results.append(run_case(case, flights[case.dataset], spec, progress))
        except Exception as e:  # one failing method must not lose the whole matrix; the report names it
            results.append(CaseResult(case, spec.out_dir / "runs" / case.key, flights[case.dataset], {}, {}, 0.0,
                                      f"{type(e).__name__}: {e}"))
    return write_report(spec, results, detectors, skipped, info, command, time.perf_counter() - t0)


__all__ = ["MatrixSpec", "MatrixCase", "CaseResult", "plan_cases", "available_detectors", "ensure_dataset",
           "run_case", "run_matrix", "write_report", "stage_groups_ms", "DATASETS", "DETECTORS",
           "PAPER_TABLE2", "PAPER_TABLE4", "PAPER_TABLE5", "PAPER_TABLE6"]

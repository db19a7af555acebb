"""`inspector compare RUN_A RUN_B [--out DIR]`: the patches of the same modules from two runs, side by side.

For every module id with a saved patch in both runs (each run's best patch by `patches.csv` score,
among the files still on disk) it writes:

- ``compare.csv``: per module the quality of both patches (frame, GSD, view angle, focus, score)
  and simple change measures of the rectified grey patches (B resized to A's size):
  ``mean_a/mean_b`` and ``d_mean`` (B - A) [grey levels], ``contrast_a/b`` (standard deviation)
  and ``d_contrast``, ``ncc`` (normalised cross-correlation, 1 = same pattern), ``mad_z`` (mean
  absolute difference after normalising each patch to zero mean, unit deviation) and
  ``changed_fraction`` (pixels whose normalised difference exceeds 1 after a 5x5 blur);
- ``sheet_NNN.png`` contact sheets: per module A | B | |B - A| (heat map), labelled, the most
  changed modules first.

Modules with a patch in only one run are listed on stdout (and at the end of compare.csv's
companion ``compare_missing.csv``).
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import dataclass
from pathlib import Path

from inspector.errors import ConfigError

CSV_FIELDS = ["module_id", "frame_a", "frame_b", "gsd_a_mm_px", "gsd_b_mm_px", "view_a_deg", "view_b_deg",
              "focus_a", "focus_b", "score_a", "score_b", "mean_a", "mean_b", "d_mean", "contrast_a", "contrast_b",
              "d_contrast", "ncc", "mad_z", "changed_fraction", "file_a", "file_b"]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_a", type=Path, help="earlier run folder (with patches.csv and patches/)")
    parser.add_argument("run_b", type=Path, help="later run folder")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: RUN_B/compare-<RUN_A name>)")
    parser.add_argument("--per-sheet", type=int, default=24, help="modules per PNG sheet (default 24)")
    parser.add_argument("--modules", type=Path, default=None, metavar="FILE",
                        help="compare only these module ids (one per line, or a CSV/GeoJSON with an id column)")


@dataclass(frozen=True, slots=True)
class BestPatch:
    """The best saved patch of one module in one run."""

    module_id: str
    frame: int
    file: Path
    gsd_mm_px: float
    view_angle_deg: float
    focus: float
    score: float


def best_patches(run_dir: Path) -> dict[str, BestPatch]:
    """Per module the best patch listed in run_dir/patches.csv whose file exists."""
    path = Path(run_dir) / "patches.csv"
    if not path.is_file():
        raise ConfigError(f"{run_dir}: no patches.csv (not a run folder with saved patches)")
    out: dict[str, BestPatch] = {}
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        need = {"module_id", "frame", "file", "score"}
        if not need <= set(r.fieldnames or []):
            raise ConfigError(f"{path}: line 1: missing columns {sorted(need - set(r.fieldnames or []))}")
        for row in r:
            try:
                bp = BestPatch(row["module_id"], int(row["frame"]), Path(run_dir) / row["file"],
                               float(row.get("gsd_mm_px") or "nan"), float(row.get("view_angle_deg") or "nan"),
                               float(row.get("focus") or "nan"), float(row["score"]))
            except ValueError as e:
                raise ConfigError(f"{path}: line {r.line_num}: {e}") from None
            if not bp.file.is_file():
                continue
            if bp.module_id not in out or bp.score > out[bp.module_id].score:
                out[bp.module_id] = bp
    return out


def change_measures(a, b) -> dict[str, float]:
    """Change measures between two grey patches of the same module (b resized to a's size).

    Returns mean_a, mean_b, d_mean, contrast_a, contrast_b, d_contrast [grey levels], ncc [-],
    mad_z [-] and changed_fraction [-] (see the module docstring).
    """
    import cv2
    import numpy as np

    a = np.asarray(a, np.float32)
    b = cv2.resize(np.asarray(b, np.float32), (a.shape[1], a.shape[0]), interpolation=cv2.INTER_AREA)
    ma, mb = float(a.mean()), float(b.mean())
    sa, sb = float(a.std()), float(b.std())
    za = (a - ma) / max(sa, 1e-6)
    zb = (b - mb) / max(sb, 1e-6)
    ncc = float((za * zb).mean())
    dz = np.abs(cv2.blur(zb, (5, 5)) - cv2.blur(za, (5, 5)))
    return {"mean_a": ma, "mean_b": mb, "d_mean": mb - ma, "contrast_a": sa, "contrast_b": sb, "d_contrast": sb - sa,
            "ncc": ncc, "mad_z": float(np.abs(zb - za).mean()), "changed_fraction": float((dz > 1.0).mean())}


def _tile(img, h: int):
    import cv2

    s = h / img.shape[0]
    return cv2.resize(img, (max(1, int(round(img.shape[1] * s))), h), interpolation=cv2.INTER_AREA)


def write_sheets(rows: list[tuple[str, object, object, dict]], out: Path, per_sheet: int, tile_h: int = 150,
                 label_w: int = 230) -> list[Path]:
    """Contact sheets: per module a label, patch A, patch B and |B - A| as a heat map."""
    import cv2
    import numpy as np

    paths = []
    for k in range(0, len(rows), per_sheet):
        lines = []
        for mid, a, b, m in rows[k:k + per_sheet]:
            ta = _tile(a, tile_h)
            tb = cv2.resize(_tile(b, tile_h), (ta.shape[1], tile_h), interpolation=cv2.INTER_AREA)
            d = np.abs(tb.astype(np.int16) - ta.astype(np.int16)).astype(np.uint8)
            heat = cv2.applyColorMap(cv2.normalize(d, None, 0, 255, cv2.NORM_MINMAX) if d.max() > 0 else d,
                                     cv2.COLORMAP_INFERNO)
            lab = np.full((tile_h, label_w, 3), 255, np.uint8)
            for j, txt in enumerate([mid, f"d_mean {m['d_mean']:+.1f}", f"d_contr {m['d_contrast']:+.1f}",
                                     f"ncc {m['ncc']:.3f}", f"changed {m['changed_fraction']:.1%}"]):
                cv2.putText(lab, txt, (6, 24 + 26 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.6 if j else 0.7, (0, 0, 0),
                            2 if j == 0 else 1, cv2.LINE_AA)
            gap = np.full((tile_h, 6, 3), 255, np.uint8)
            line = np.hstack([lab, cv2.cvtColor(ta, cv2.COLOR_GRAY2BGR), gap, cv2.cvtColor(tb, cv2.COLOR_GRAY2BGR), gap,
                              heat])
            lines.append(line)
        width = max(x.shape[1] for x in lines)
        head = np.full((34, width, 3), 255, np.uint8)
        cv2.putText(head, "module        run A        run B        |B - A|", (6, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                    (0, 0, 0), 1, cv2.LINE_AA)
        body = [head] + [np.pad(x, ((0, 6), (0, width - x.shape[1]), (0, 0)), constant_values=255) for x in lines]
        p = out / f"sheet_{k // per_sheet + 1:03d}.png"
        cv2.imwrite(str(p), np.vstack(body))
        paths.append(p)
    return paths


def run(args: argparse.Namespace) -> int:
    import cv2

    a_dir, b_dir = Path(args.run_a), Path(args.run_b)
    if args.per_sheet < 1:
        raise ConfigError(f"--per-sheet = {args.per_sheet} must be >= 1")
    pa, pb = best_patches(a_dir), best_patches(b_dir)
    common = sorted(set(pa) & set(pb))
    if args.modules is not None:
        from inspector.mission.reinspection import _from_csv, _from_text

        text = Path(args.modules).read_text() if Path(args.modules).is_file() else None
        if text is None:
            raise ConfigError(f"{args.modules}: file not found")
        wanted = {m for m, _ in (_from_csv(text, str(args.modules), []) if str(args.modules).endswith(".csv")
                                 else _from_text(text))}
        common = [m for m in common if m in wanted]
    only_a, only_b = sorted(set(pa) - set(pb)), sorted(set(pb) - set(pa))
    if not common:
        raise ConfigError(f"{a_dir} and {b_dir} have no module with a saved patch in both runs "
                          f"({len(pa)} and {len(pb)} modules)")
    out = Path(args.out) if args.out is not None else b_dir / f"compare-{a_dir.name}"
    out.mkdir(parents=True, exist_ok=True)
    rows, table = [], []
    for mid in common:
        A, B = pa[mid], pb[mid]
        ia, ib = cv2.imread(str(A.file), cv2.IMREAD_GRAYSCALE), cv2.imread(str(B.file), cv2.IMREAD_GRAYSCALE)
        if ia is None or ib is None:
            raise ConfigError(f"cannot read patch {A.file if ia is None else B.file}")
        m = change_measures(ia, ib)
        rows.append((mid, ia, ib, m))
        table.append({"module_id": mid, "frame_a": A.frame, "frame_b": B.frame, "gsd_a_mm_px": A.gsd_mm_px,
                      "gsd_b_mm_px": B.gsd_mm_px, "view_a_deg": A.view_angle_deg, "view_b_deg": B.view_angle_deg,
                      "focus_a": A.focus, "focus_b": B.focus, "score_a": A.score, "score_b": B.score, **m,
                      "file_a": str(A.file), "file_b": str(B.file)})
    order = sorted(range(len(rows)), key=lambda i: -rows[i][3]["changed_fraction"])
    with open(out / "compare.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for i in order:
            w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in table[i].items()})
    with open(out / "compare_missing.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["module_id", "only_in"])
        w.writerows([[m, "a"] for m in only_a] + [[m, "b"] for m in only_b])
    sheets = write_sheets([rows[i] for i in order], out, args.per_sheet)
    print(f"{len(common)} modules in both runs ({len(only_a)} only in {a_dir.name}, {len(only_b)} only in "
          f"{b_dir.name}); most changed:")
    for i in order[:5]:
        m = rows[i][3]
        print(f"  {rows[i][0]}: changed {m['changed_fraction']:.1%}, d_mean {m['d_mean']:+.1f}, ncc {m['ncc']:.3f}")
    print(f"wrote {out / 'compare.csv'} and {len(sheets)} sheet(s) {', '.join(p.name for p in sheets)}")
    return 0

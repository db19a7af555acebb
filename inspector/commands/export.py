"""`inspector export RUN --out DIR`: the defectoscopy bundle of a run.

Layout (modelled on PV-Hawk's output, so its users find their way: one folder of patches per
module, a GeoJSON of the modules with their corner coordinates, and a flat index)::

    DIR/patches/<module_id>/<frame>.png   rectified patches, best first in index.csv
    DIR/modules.geojson                   one Polygon per inspected module: corners [lon, lat, h]
                                          TL, TR, BR, BL (+ closing point); properties module_id,
                                          row, bench, line, col, status, n_patches, best_patch,
                                          gsd_mm_px, view_angle_deg, quality (or reason)
    DIR/index.csv                         module_id,row,bench,line,col,rank,patch,frame,t_s,
                                          distance_m,view_angle_deg,gsd_mm_px,focus,glare_fraction,
                                          score,center_lon_deg,center_lat_deg,center_h_m
    DIR/README.txt                        what is where
"""

from __future__ import annotations

import argparse
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", type=Path, help="run folder (inspector sim / fly)")
    parser.add_argument("--out", type=Path, required=True, help="bundle folder (created; must be empty)")


def export_bundle(run: Path, out: Path) -> dict:
    """Build the bundle; returns {"modules": n, "with_patch": n, "patches": n}."""
    import csv
    import json
    import shutil

    from inspector.errors import InspectorError
    from inspector.plant import load_plant

    run, out = Path(run), Path(out)
    for f in ("plant.geojson", "coverage.geojson", "patches.csv"):
        if not (run / f).exists():
            raise InspectorError(f"{run}: not a run folder ({f} is missing)")
    if out.exists() and any(out.iterdir()):
        raise InspectorError(f"{out}: exists and is not empty")
    plant = load_plant(run / "plant.geojson")
    cov = json.loads((run / "coverage.geojson").read_text())
    rows: dict[str, list[dict]] = {}
    with open(run / "patches.csv") as fh:
        for r in csv.DictReader(fh):
            if (run / r["file"]).exists():
                rows.setdefault(r["module_id"], []).append(r)
    (out / "patches").mkdir(parents=True)
    feats, index, n_p = [], [], 0
    lon, lat, h = plant.frame.to_geodetic(plant.centers_m)
    for f in cov["features"]:
        props = f["properties"]
        mid = props["id"]
        i = plant.index(mid)
        m = plant.modules[i]
        kept = sorted(rows.get(mid, []), key=lambda r: -float(r["score"]))
        files = []
        for rank, r in enumerate(kept):
            dst = out / "patches" / mid / Path(r["file"]).name
            dst.parent.mkdir(exist_ok=True)
            shutil.copy2(run / r["file"], dst)
            rel = str(dst.relative_to(out))
            files.append(rel)
            n_p += 1
            index.append([mid, m.row, m.bench, m.line, m.col, rank, rel, r["frame"], r["t_s"], r["distance_m"],
                          r["view_angle_deg"], r["gsd_mm_px"], r["focus"], r["glare_fraction"], r["score"],
                          f"{float(lon[i]):.9f}", f"{float(lat[i]):.9f}", f"{float(h[i]):.3f}"])
        p = {"module_id": mid, "row": m.row, "bench": m.bench, "line": m.line, "col": m.col,
             "status": props.get("status"), "n_patches": len(files), "best_patch": files[0] if files else None}
        for k in ("gsd_mm_px", "view_angle_deg", "distance_m", "quality", "reason"):
            if k in props:
                p[k] = props[k]
        feats.append({"type": "Feature", "geometry": f["geometry"], "properties": p})
    (out / "modules.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    with open(out / "index.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["module_id", "row", "bench", "line", "col", "rank", "patch", "frame", "t_s", "distance_m",
                    "view_angle_deg", "gsd_mm_px", "focus", "glare_fraction", "score", "center_lon_deg",
                    "center_lat_deg", "center_h_m"])
        w.writerows(index)
    with_patch = sum(1 for f in feats if f["properties"]["n_patches"])
    (out / "README.txt").write_text(
        f"Defectoscopy bundle of {run.name}: {len(feats)} modules, {with_patch} with patches, {n_p} patches.\n"
        "patches/<module_id>/<frame>.png: rectified module patches (module ids row-bench-line-col).\n"
        "modules.geojson: module polygons, corners [lon, lat, h] TL, TR, BR, BL seen from the front.\n"
        "index.csv: one line per patch, rank 0 = best.\n")
    return {"modules": len(feats), "with_patch": with_patch, "patches": n_p}


def run(args: argparse.Namespace) -> int:
    r = export_bundle(args.run, args.out)
    print(f"{args.out}: {r['modules']} modules, {r['with_patch']} with patches, {r['patches']} patches")
    return 0

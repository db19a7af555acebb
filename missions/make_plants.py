"""Generate the plant GeoJSONs of the ready missions (deterministic; the outputs are committed).

    python missions/make_plants.py            # writes missions/<name>.geojson for every plant
    python missions/make_plants.py --check    # exit 1 if a committed file differs from the generator

The plants replicate the paper's datasets (Table 1) with neighbouring rows so that they appear
in the images as they do in the paper:

- ``ppa1``: inspected row 1 = 3 benches of 26 + 26 + 25 columns, 2 lines portrait (154 modules),
  rows 0 (in front) and 2 (behind) alike;
- ``ppa2``: inspected row 1 = 10 benches, 2 lines portrait (462 modules), light benches 0-4 and
  dark benches 5-9 (the paper's darker modules), neighbouring rows 0 and 2;
- ``ppb``: inspected row 1 = 2 benches of 35 columns, 5 lines landscape (350 modules),
  neighbouring rows 0 and 2;
- ``plant_a_full``: a plant like the paper's plant A for scale tests: 14 rows of 2-line portrait
  benches, 274 x 139 m, 4974 modules, rolling terrain.

Module: 1.956 x 0.992 m (a common 72-cell size), 2 cm gaps, 25 deg tilt facing south,
bench gaps 1.2 m. Origins near Prague like the paper's plants, ~300 m ellipsoidal height.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from inspector.plant import LayoutSpec, Plant, generate_layout, plant_to_geojson

HERE = Path(__file__).resolve().parent


def _row_len_m(cols: tuple[int, ...], spec: LayoutSpec) -> float:
    w, g = spec.module_width_m, spec.module_gap_m
    return sum(n * w + (n - 1) * g for n in cols) + (len(cols) - 1) * spec.bench_gap_m


def _centred(spec: LayoutSpec) -> LayoutSpec:
    """Place the plant so that the origin is near its centre (rows of different lengths centred)."""
    lengths = [_row_len_m(r, spec) for r in spec.benches_cols]
    full = max(lengths)
    depth = (len(spec.benches_cols) - 1) * spec.row_pitch_m
    offsets = tuple((full - L) / 2.0 + (spec.row_offsets_m[i] if i < len(spec.row_offsets_m) else 0.0)
                    for i, L in enumerate(lengths))
    return dataclasses.replace(spec, row_offsets_m=offsets, first_row_origin_m=(-full / 2.0, -depth / 2.0, 0.0))


def _with_types(plant: Plant, type_of) -> Plant:
    """A copy whose module `type` is type_of(module)."""
    mods = [dataclasses.replace(m, type=type_of(m)) for m in plant.modules]
    return Plant(plant.info, mods)


def ppa1() -> Plant:
    row = (26, 26, 25)
    spec = _centred(LayoutSpec(benches_cols=(row, row, row), lines_per_bench=2, orientation="portrait",
                               row_pitch_m=7.5, row_offsets_m=(0.6, 0.0, -0.4), terrain_amplitude_m=0.3,
                               terrain_wavelength_m=90.0, type_pattern=("light",)))
    return generate_layout(spec, "ppa1", (14.4012, 50.1034, 300.0))


def ppa2() -> Plant:
    row = (23, 23, 23, 23, 24, 23, 23, 23, 23, 23)  # 231 columns x 2 lines = 462
    spec = _centred(LayoutSpec(benches_cols=(row, row, row), lines_per_bench=2, orientation="portrait",
                               row_pitch_m=7.5, row_offsets_m=(-0.5, 0.0, 0.7), terrain_amplitude_m=0.6,
                               terrain_wavelength_m=150.0))
    plant = generate_layout(spec, "ppa2", (14.4493, 50.0821, 310.0))
    return _with_types(plant, lambda m: "light" if m.bench < 5 else "dark")


def ppb() -> Plant:
    row = (35, 35)  # 70 columns x 5 lines = 350
    spec = _centred(LayoutSpec(benches_cols=(row, row, row), lines_per_bench=5, orientation="landscape",
                               row_pitch_m=10.5, row_offsets_m=(0.8, 0.0, -1.1), bench_gap_m=1.4,
                               tilt_deg=20.0, terrain_amplitude_m=0.3, terrain_wavelength_m=90.0))
    return generate_layout(spec, "ppb", (14.3826, 50.1187, 295.0))


def plant_a_full() -> Plant:
    benches = [10, 10, 10, 9, 8, 7, 6, 6, 6, 5, 5, 5, 5, 4]  # benches per row, front to back
    rows = []
    for r, n in enumerate(benches):
        cols = [26] * n
        if r >= len(benches) - 9:
            cols[-1] = 25  # trim so the plant has 4974 modules
        rows.append(tuple(cols))
    spec = _centred(LayoutSpec(benches_cols=tuple(rows), lines_per_bench=2, orientation="portrait",
                               row_pitch_m=10.4, terrain_amplitude_m=1.5, terrain_wavelength_m=120.0,
                               type_pattern=("light", "light", "dark")))
    return generate_layout(spec, "plant_a_full", (14.4170, 50.0960, 300.0))


PLANTS = {"ppa1": ppa1, "ppa2": ppa2, "ppb": ppb, "plant_a_full": plant_a_full}


def geojson_text(plant: Plant) -> str:
    """The exact bytes written for a plant (compact JSON, one feature per line for readable diffs)."""
    doc = plant_to_geojson(plant)
    feats = doc.pop("features")
    head = json.dumps(doc, separators=(",", ":"))[:-1]
    body = ",\n".join(json.dumps(f, separators=(",", ":")) for f in feats)
    return f'{head},"features":[\n{body}\n]}}\n'


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=HERE, help="output folder (default: missions/)")
    ap.add_argument("--only", choices=sorted(PLANTS), help="generate one plant only")
    ap.add_argument("--check", action="store_true", help="compare with the files instead of writing")
    args = ap.parse_args(argv)
    stale = 0
    for name, make in PLANTS.items():
        if args.only and name != args.only:
            continue
        plant = make()
        text = geojson_text(plant)
        path = args.out / f"{name}.geojson"
        if args.check:
            same = path.exists() and path.read_text() == text
            stale += not same
            print(f"{path}: {'up to date' if same else 'DIFFERS from the generator'}")
        else:
            path.write_text(text)
            lo, hi = plant.bounds_m()
            print(f"{path}: {len(plant)} modules, {len(plant.row_ids())} rows, "
                  f"{hi[0] - lo[0]:.1f} x {hi[1] - lo[1]:.1f} m")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())

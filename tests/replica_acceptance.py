"""Issue-5 acceptance figures of a replay run against its flight folder's truth.

Used by the replica regression tests (tests/test_association.py) and from the shell:

    .venv/bin/python -m tests.replica_acceptance RUN_DIR FLIGHT_DIR

Figures (all counted over the processed frames of the run):

* gaps: every truth/gaps.csv row is a possible gap instance; it is found when a reported gap
  point lies within `gap_tol_px` of it (one-to-one, nearest first, as `inspector eval`), split
  into the inspected row and the other rows; `gap_false` = reported points matching none.
* ids: a detection matched to a true module (IoU >= 0.5) and carrying a module id is checked;
  `id_wrong` counts wrong ids of the inspected row, `neighbour_frames` the frames where a
  module of another row was given an id at all.
* bench end: an "end episode" is a run of consecutive processed frames in which a row end of
  the inspected row (its first or last column, every line) is fully visible; `end_latency`
  lists, per episode, the frames from its start to the first frame reporting `bench_end`
  (None: never reported in the episode).
* `assoc_first_frame`: index (in processed order) of the first frame with any module id.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def _truth_visible(flight: Path) -> dict[int, tuple[list[str], np.ndarray]]:
    import csv

    out: dict[int, tuple[list, list]] = {}
    with open(flight / "truth" / "visible.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            ids, qs = out.setdefault(int(r["frame"]), ([], []))
            ids.append(r["module_id"])
            qs.append([[float(r[f"u{i}"]), float(r[f"v{i}"])] for i in range(4)])
    return {f: (ids, np.array(qs, float).reshape(-1, 4, 2)) for f, (ids, qs) in out.items()}


def _truth_gaps(flight: Path) -> dict[int, list[tuple[int, float, float]]]:
    import csv

    out: dict[int, list] = {}
    p = flight / "truth" / "gaps.csv"
    if not p.exists():
        return out
    with open(p, newline="") as fh:
        for r in csv.DictReader(fh):
            out.setdefault(int(r["frame"]), []).append((int(r["row"]), float(r["u_px"]), float(r["v_px"])))
    return out


def _match_points(d: np.ndarray, t: np.ndarray, tol_px: float) -> set[int]:
    """Indices of t matched one-to-one (nearest first) by points of d within tol_px."""
    from inspector.evaluation import match_points

    return match_points(d, t, tol_px)[1]


def acceptance(run: str | Path, flight: str | Path, gap_tol_px: float = 25.0) -> dict:
    """The acceptance figures of one run (see the module docstring)."""
    from inspector.evaluation import match_quads
    from inspector.plant import load_plant

    run, flight = Path(run), Path(flight)
    import tomllib

    meta = tomllib.loads((flight / "flight.toml").read_text())
    rj = json.loads((run / "run.json").read_text()) if (run / "run.json").exists() else {}
    row = int(rj.get("inspected_row", meta["inspected_row"]))
    plant = load_plant(flight / "plant.geojson")
    b0, b1 = plant.benches(row)[0], plant.benches(row)[-1]
    end_sets = [set(plant.ids[i] for i in b0.grid[:, 0] if i >= 0), set(plant.ids[i] for i in b1.grid[:, -1] if i >= 0)]
    vis = _truth_visible(flight)
    tgaps = _truth_gaps(flight)
    res = {"frames": 0, "gap_possible_row": 0, "gap_found_row": 0, "gap_possible_other": 0, "gap_found_other": 0,
           "gap_false": 0, "id_checked": 0, "id_wrong": 0, "neighbour_frames": 0, "neighbour_ids": 0,
           "assoc_first_frame": None, "end_latency": [], "wrong_examples": []}
    episode = None  # processed-frame index where the current end episode started, found flag
    frames = [json.loads(x) for x in (run / "detections.jsonl").read_text().splitlines() if x.strip()]
    for n, d in enumerate(frames):
        f = int(d["frame"])
        res["frames"] += 1
        mods = d.get("modules", [])
        dq = np.array([m["corners_px"] for m in mods], float).reshape(-1, 4, 2)
        dids = [m.get("module_id") for m in mods]
        tids, tq = vis.get(f, ([], np.zeros((0, 4, 2))))
        if res["assoc_first_frame"] is None and any(i is not None for i in dids):
            res["assoc_first_frame"] = n
        m = match_quads(dq, tq, 0.5)
        nb = 0
        for i, j, _ in m.pairs:
            if dids[i] is None:
                continue
            true_row = int(tids[j].split("-")[0])
            if true_row != row:
                nb += 1
                continue
            res["id_checked"] += 1
            if dids[i] != tids[j]:
                res["id_wrong"] += 1
                if len(res["wrong_examples"]) < 10:
                    res["wrong_examples"].append((f, dids[i], tids[j]))
        res["neighbour_ids"] += nb
        res["neighbour_frames"] += int(nb > 0)
        # gaps
        tg = tgaps.get(f, [])
        tp = np.array([[u, v] for _, u, v in tg], float).reshape(-1, 2)
        gp = np.array([[g["u_px"], g["v_px"]] for g in d.get("gaps", [])], float).reshape(-1, 2)
        found = _match_points(gp, tp, gap_tol_px)
        for j, (r, _, _) in enumerate(tg):
            key = "row" if r == row else "other"
            res[f"gap_possible_{key}"] += 1
            res[f"gap_found_{key}"] += int(j in found)
        res["gap_false"] += len(gp) - len(found)
        # bench end episodes
        seen = set(tids)
        in_view = any(s <= seen for s in end_sets)
        if in_view:
            if episode is None:
                episode = [n, None]
                res["end_latency"].append(None)
            if episode[1] is None and d.get("bench_end"):
                episode[1] = n - episode[0]
                res["end_latency"][-1] = episode[1]
        else:
            episode = None
    pos = res["gap_possible_row"] + res["gap_possible_other"]
    res["gaps_success"] = (res["gap_found_row"] + res["gap_found_other"]) / pos if pos else float("nan")
    res["gaps_success_row"] = res["gap_found_row"] / res["gap_possible_row"] if res["gap_possible_row"] else float("nan")
    res["id_accuracy"] = 1 - res["id_wrong"] / res["id_checked"] if res["id_checked"] else float("nan")
    return res


if __name__ == "__main__":
    r = acceptance(sys.argv[1], sys.argv[2])
    print(json.dumps(r, indent=None, default=str))

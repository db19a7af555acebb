"""The mission summary (summary.json) and report (report.md + report.png) of a run folder.

summary.json fields (stable): ``landed``, ``modules_total``, ``modules_with_valid_patch``,
``coverage``, ``standoff_rms_m``, ``view_angle_err_p95_deg``, ``setpoint_rate_hz``,
``setpoint_gap_p99_s``, ``faults``, ``outcome``, plus ``success`` (the mission completed,
landed and coverage >= threshold; an aborted mission is no success whatever it covered), ``coverage_threshold``, ``error_source`` ("truth" in sim: true camera vs the
row; "estimate" in fly: the filtered pose), ``standoff_rms_gnss_only_m`` (the same flight
without the vision offset: every sample moved by the offset the vision estimated -- the
vehicle tracks its setpoint in its own GNSS frame, so that is where a GNSS-only setpoint would
have put the camera), ``setpoint_gap_max_s``, ``frames_processed``, ``processing_fps``,
``detector``, ``detector_ms_median``, ``rows_done``, ``duration_s``, ``events_tail``.

With ``mission.camera = "both"`` (`thermal_summary`): ``thermal_modules_with_patch`` (inspected
modules with a radiometric patch), ``thermal_coverage`` (that / ``modules_total``),
``thermal_patches_csv`` (the per-module statistics table, keyed by ``module_id`` like
patches.csv), ``thermal_top5`` (the five largest ``delta_max_k``: module_id, max_c, delta_max_k,
rank), ``thermal_quads_offered`` / ``thermal_quads_outside`` / ``thermal_quads_refused`` (RGB patches
offered to the thermal frame / whose quad was not fully inside it / whose detection lay more than
half a module from the pose's quad). ``success`` stays the RGB criterion.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

SUMMARY_FIELDS = ("landed", "modules_total", "modules_with_valid_patch", "coverage", "standoff_rms_m",
                  "view_angle_err_p95_deg", "setpoint_rate_hz", "setpoint_gap_p99_s", "faults", "outcome")


def _num(v):
    if v is None:
        return None
    v = float(v)
    return None if not math.isfinite(v) else round(v, 4)


def build_summary(result, modules_total: int, modules_with_valid_patch: int, coverage_threshold: float,
                  faults: list[str], detector: str, extra: dict | None = None) -> dict:
    """summary.json content from a MissionResult and the patch store's coverage."""
    st = result.stats
    rate, gap99, gapmax = st.setpoint_rate_and_gap()
    se = np.asarray(st.standoff_err_m, float)
    ve = np.asarray(st.view_err_deg, float)
    sg = np.asarray(st.standoff_err_gnss_only_m, float)
    cov = modules_with_valid_patch / modules_total if modules_total else 0.0
    dur = result.duration_s
    s = {
        "landed": bool(result.landed),
        "modules_total": int(modules_total),
        "modules_with_valid_patch": int(modules_with_valid_patch),
        "coverage": round(cov, 4),
        "standoff_rms_m": _num(np.sqrt(np.mean(se ** 2))) if se.size else None,
        "view_angle_err_p95_deg": _num(np.percentile(np.abs(ve), 95)) if ve.size else None,
        "setpoint_rate_hz": _num(rate),
        "setpoint_gap_p99_s": _num(gap99),
        "faults": list(faults),
        "outcome": result.outcome,
        "success": bool(result.outcome == "completed" and result.landed and cov >= coverage_threshold),
        "coverage_threshold": coverage_threshold,
        "error_source": st.err_source,
        "standoff_rms_gnss_only_m": _num(np.sqrt(np.mean(sg ** 2))) if sg.size else None,
        "standoff_mean_m": _num(se.mean()) if se.size else None,
        "standoff_mean_gnss_only_m": _num(sg.mean()) if sg.size else None,
        "setpoint_gap_max_s": _num(gapmax),
        "frames_processed": int(result.frames_processed),
        "processing_fps": _num(len(st.frame_t_s) / (st.frame_t_s[-1] - st.frame_t_s[0]))
        if len(st.frame_t_s) > 2 else None,
        "detector": detector,
        "detector_ms_median": _num(np.median(st.detector_ms)) if st.detector_ms else None,
        "rows_done": list(result.rows_done),
        "duration_s": _num(dur),
        "events_tail": list(result.events[-15:]),
    }
    if extra:
        s.update(extra)
    return s


def thermal_summary(rows: list[dict], inspected_ids, patcher=None) -> dict:
    """summary.json fields of the radiometric patches (module docstring).

    Parameters
    ----------
    rows : `ThermalPatchStore.close()` rows (THERMAL_CSV_FIELDS), ranked
    inspected_ids : module ids of the planned rows
    patcher : the mission's `ThermalPatcher` (offer counters), or None
    """
    ids = set(inspected_ids)
    n = sum(1 for r in rows if r["module_id"] in ids)
    top = sorted(rows, key=lambda r: r["rank"])[:5]
    out = {"thermal_modules_with_patch": n, "thermal_coverage": round(n / len(ids), 4) if ids else 0.0,
           "thermal_patches_csv": "thermal_patches.csv",
           "thermal_top5": [{k: r[k] for k in ("module_id", "max_c", "delta_max_k", "rank")} for r in top]}
    if patcher is not None:
        out["thermal_quads_offered"] = int(patcher.n_offered)
        out["thermal_quads_outside"] = int(patcher.n_outside)
        out["thermal_quads_refused"] = int(patcher.n_refused)
    return out


def write_report(run_dir: Path, summary: dict, result, plan, plant, coverage_doc: dict | None) -> None:
    """report.md and report.png (plan vs flown, coverage map, errors, GNSS-only vs closed loop)."""
    run_dir = Path(run_dir)
    st = result.stats
    try:
        _plot(run_dir / "report.png", summary, st, plan, plant, coverage_doc)
        png = "![report](report.png)"
    except Exception as e:  # a plotting failure must not lose the run's report
        png = f"(plot failed: {type(e).__name__}: {e})"
    lines = [f"# Mission report: {plan.mission}", "",
             f"Outcome: **{summary['outcome']}**, landed: **{summary['landed']}**, success: **{summary['success']}**",
             "", "| metric | value | acceptance |", "|---|---|---|",
             f"| coverage | {summary['coverage']:.1%} ({summary['modules_with_valid_patch']} / "
             f"{summary['modules_total']}) | >= {summary['coverage_threshold']:.0%} |",
             f"| standoff RMS error ({summary['error_source']}) | {_fmt(summary['standoff_rms_m'], 'm')} | <= 0.3 m |",
             f"| view angle error p95 | {_fmt(summary['view_angle_err_p95_deg'], 'deg')} | <= 3 deg |",
             f"| setpoint rate | {_fmt(summary['setpoint_rate_hz'], 'Hz')} | >= 20 Hz |",
             f"| setpoint gap p99 (max) | {_fmt(summary['setpoint_gap_p99_s'], 's')} "
             f"({_fmt(summary['setpoint_gap_max_s'], 's')}) | <= 0.1 s |",
             f"| frames processed | {summary['frames_processed']} at {_fmt(summary['processing_fps'], 'fps')} | |",
             f"| detector | {summary['detector']} ({_fmt(summary['detector_ms_median'], 'ms')} median) | |",
             "", "## GNSS-only vs vision-closed-loop", "",
             "| | standoff RMS | standoff mean |", "|---|---|---|",
             f"| vision-closed-loop (flown) | {_fmt(summary['standoff_rms_m'], 'm')} | {_fmt(summary['standoff_mean_m'], 'm')} |",
             f"| GNSS-only (same flight without the vision offset) | {_fmt(summary['standoff_rms_gnss_only_m'], 'm')} | "
             f"{_fmt(summary['standoff_mean_gnss_only_m'], 'm')} |", "",
             "The GNSS-only line moves every flown sample by the model-minus-vehicle offset that vision "
             "estimated: the vehicle tracks its setpoints in its own GNSS frame, so a setpoint without that "
             "offset puts the true camera exactly there.", "",
             f"Faults: {', '.join(summary['faults']) or 'none'}", ""]
    if "thermal_modules_with_patch" in summary:
        lines += ["## Thermal (radiometric patches)", "",
                  f"Modules with a radiometric patch: **{summary['thermal_modules_with_patch']} / "
                  f"{summary['modules_total']}** ({summary['thermal_coverage']:.1%}); statistics per module in "
                  f"`{summary['thermal_patches_csv']}`, 16-bit TIFFs (T_C = DN * 0.01 - 273.15) in "
                  f"`thermal_patches/`.", "", "Hottest modules (max minus the row median):", "",
                  "| rank | module | max [degC] | delta max [K] |", "|---|---|---|---|"]
        lines += [f"| {r['rank']} | {r['module_id']} | {r['max_c']:.2f} | {r['delta_max_k']:+.2f} |"
                  for r in summary["thermal_top5"]]
        lines += [""]
    if "reinspection" in summary:
        lines += reinspection_lines(summary["reinspection"])
    lines += [png, "", "## Events", "", "```"]
    lines += list(result.events) + ["```", ""]
    (run_dir / "report.md").write_text("\n".join(lines))


REINSPECTION_HEADING = "## Re-inspection"


def reinspection_lines(ri: dict) -> list[str]:
    """The report's re-inspection section from the summary's ``reinspection`` fields: segments and
    their anchors, the close-ups (with the sim truth's verification when present) and the distances:
    planned, flown (telemetry) and the full-row mission's, planned and, when given, flown."""
    def m(v):
        return "-" if v is None else f"{v:.1f} m"

    def num(v, digits):  # a close-up without a patch has no GSD (nan)
        return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"

    def ratio(v):
        return "-" if v is None else f"{v:.3f}"

    lines = [REINSPECTION_HEADING, "",
             f"Targets: {ri.get('targets', '-')}, close-ups saved: **{ri.get('closeups_saved', '-')} / "
             f"{ri.get('closeups_planned', '-')}**"
             + (f", verified by the truth: **{ri['closeups_verified']}**" if "closeups_verified" in ri else ""), "",
             "| segment | row | benches | anchor |", "|---|---|---|---|"]
    for sg in ri.get("segments", []):
        lines.append(f"| {sg['index'] + 1} | {sg['row']} | {', '.join(map(str, sg['benches']))} | "
                     f"{sg['anchor_type']} {'/'.join(map(str, sg['anchor_benches']))} |")
    if ri.get("closeups"):
        lines += ["", "| module | state | saved | GSD [mm/px] | view [deg] | verified |", "|---|---|---|---|---|---|"]
        for c in ri["closeups"]:
            lines.append(f"| {c['module_id']} | {c['state']} | {c['saved']} | {num(c['gsd_mm_px'], 2)} | "
                         f"{num(c['view_angle_deg'], 1)} | {c.get('verified', '-')} |")
    lines += ["", "| distance | re-inspection | full-row mission | ratio |", "|---|---|---|---|",
              f"| planned | {m(ri.get('plan_distance_m'))} | {m(ri.get('full_row_plan_distance_m'))} | "
              f"{ratio(ri.get('plan_ratio'))} |",
              f"| flown (telemetry) vs the full-row plan | {m(ri.get('flown_distance_m'))} | "
              f"{m(ri.get('full_row_plan_distance_m'))} | {ratio(ri.get('flown_ratio_to_full_row_plan'))} |"]
    if ri.get("full_row_flown_distance_m") is not None:
        lines.append(f"| flown vs the flown full-row mission (`{ri.get('full_row_run', '-')}`) | "
                     f"{m(ri.get('flown_distance_m'))} | {m(ri['full_row_flown_distance_m'])} | "
                     f"{ratio(ri.get('flown_ratio_to_full_row_flown'))} |")
    return lines + [""]


def replace_reinspection_section(run_dir: Path, ri: dict) -> None:
    """Rewrite report.md's re-inspection section with `ri` (the sim adds the truth and the distances
    after the flight wrote the report); appended before the plot when the report has none."""
    path = Path(run_dir) / "report.md"
    text = path.read_text() if path.exists() else ""
    lines = text.split("\n")
    new = reinspection_lines(ri)
    if REINSPECTION_HEADING in lines:
        a = lines.index(REINSPECTION_HEADING)
        b = next((i for i in range(a + 1, len(lines)) if lines[i].startswith("## ") or lines[i].startswith("![")
                  or lines[i].startswith("(plot failed")), len(lines))
        lines[a:b] = new
    else:
        at = next((i for i, ln in enumerate(lines) if ln.startswith("![") or ln == "## Events"), len(lines))
        lines[at:at] = new
    path.write_text("\n".join(lines))


def _fmt(v, unit: str) -> str:
    return "-" if v is None else f"{v:.3f} {unit}"


def _plot(path: Path, summary: dict, st, plan, plant, coverage_doc: dict | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(13, 9))
    a = ax[0, 0]
    c = plant.corners_m
    status = {}
    if coverage_doc:
        for f in coverage_doc["features"]:
            status[f["properties"]["id"]] = f["properties"]["status"]
    for i, mid in enumerate(plant.ids):
        s = status.get(mid)
        col = "#2ca02c" if s == "ok" else ("#d62728" if s == "missing" else "#cccccc")
        a.fill(c[i, :, 0], c[i, :, 1], color=col, lw=0)
    for rp in plan.rows:
        a.plot([rp.start_m[0], rp.end_m[0]], [rp.start_m[1], rp.end_m[1]], "b--", lw=1, label=f"plan row {rp.row}")
    if st.track_true_m:
        t = np.asarray(st.track_true_m)
        a.plot(t[:, 1], t[:, 2], "k-", lw=0.8, label=f"flown ({st.err_source})")
    if st.track_est_m:
        t = np.asarray(st.track_est_m)
        a.plot(t[:, 1], t[:, 2], ".", color="orange", ms=2, label="vision/Kalman estimate")
    a.set_aspect("equal")
    a.set_title("plan vs flown; coverage (green = valid patch, red = missing)")
    a.legend(fontsize=7, loc="best")
    a = ax[0, 1]
    if st.err_t_s:
        a.plot(st.err_t_s, st.standoff_err_m, label="vision-closed-loop")
        a.plot(st.err_t_s, st.standoff_err_gnss_only_m, label="GNSS-only (same flight, no vision offset)")
        a.axhline(0.3, color="r", ls=":")
        a.axhline(-0.3, color="r", ls=":")
    a.set_title("standoff error [m]")
    a.set_xlabel("t [s]")
    a.legend(fontsize=7)
    a = ax[1, 0]
    if st.err_t_s:
        a.plot(st.err_t_s, st.view_err_deg)
        a.axhline(3, color="r", ls=":")
        a.axhline(-3, color="r", ls=":")
    a.set_title("view angle error [deg]")
    a.set_xlabel("t [s]")
    a = ax[1, 1]
    t = np.asarray(st.setpoint_t_s)
    if t.size > 2:
        a.plot(t[1:] - t[0], np.diff(t) * 1e3, lw=0.6)
        a.axhline(100, color="r", ls=":")
    a.set_title("setpoint interval [ms]")
    a.set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_summary(run_dir: Path, summary: dict) -> None:
    (Path(run_dir) / "summary.json").write_text(json.dumps(summary, indent=2))


def truth_check(run_dir: Path, match_px: float = 20.0) -> dict:
    """Sim only: score the association and the patches against the flight folder's truth.

    A detection with a module id is matched to the truth module whose visible quad centre is
    nearest (within `match_px`); a patch (patches.csv: module id, frame) is *verified* when the
    detection carrying that id in that frame is the image of that very module. Frames marked
    ``ids_provisional`` (the anchor's ids before the row check verified the row; no patch is saved
    from them) are scored apart: ``provisional_id_accuracy``.
    """
    import csv
    from collections import defaultdict

    run_dir = Path(run_dir)
    vis_path = run_dir / "flight" / "truth" / "visible.csv"
    if not vis_path.exists():
        return {}
    vis: dict[int, dict[str, np.ndarray]] = defaultdict(dict)
    with open(vis_path) as fh:
        for r in csv.DictReader(fh):
            c = np.array([float(r[k]) for k in ("u0", "v0", "u1", "v1", "u2", "v2", "u3", "v3")]).reshape(4, 2)
            vis[int(r["frame"])][r["module_id"]] = c.mean(axis=0)
    good = bad = p_good = p_bad = 0
    right: dict[tuple[int, str], bool] = {}
    with open(run_dir / "detections.jsonl") as fh:
        for line in fh:
            d = json.loads(line)
            f = int(d["frame"])
            if not vis.get(f):
                continue
            ids = list(vis[f])
            cs = np.array([vis[f][i] for i in ids])
            for m in d["modules"]:
                if not m.get("module_id"):
                    continue
                c = np.asarray(m["corners_px"], float).mean(axis=0)
                dist = np.linalg.norm(cs - c, axis=1)
                k = int(np.argmin(dist))
                if dist[k] > match_px:
                    continue
                ok = ids[k] == m["module_id"]
                if d.get("ids_provisional"):
                    p_good += ok
                    p_bad += not ok
                    continue
                good += ok
                bad += not ok
                right[(f, m["module_id"])] = ok
    verified, wrong = set(), set()
    pc = run_dir / "patches.csv"
    if pc.exists():
        kept = {p.parent.name + "/" + p.stem for p in (run_dir / "patches").glob("*/*.png")}
        with open(pc) as fh:
            for r in csv.DictReader(fh):
                key = (int(r["frame"]), r["module_id"])
                if f"{r['module_id']}/{int(r['frame']):06d}" not in kept:
                    continue
                if right.get(key):
                    verified.add(r["module_id"])
                elif key in right:
                    wrong.add(r["module_id"])
    return {"association_id_accuracy": round(good / (good + bad), 4) if good + bad else None,
            "associations_scored": good + bad,
            "provisional_id_accuracy": round(p_good / (p_good + p_bad), 4) if p_good + p_bad else None,
            "provisional_associations_scored": p_good + p_bad, "modules_with_verified_patch": len(verified),
            "modules_with_wrong_patch": len(wrong - verified)}

"""Run the registered benchmarks and write one JSON file with the numbers and the machine.

    python -m bench.run --out bench/results.json            # every benchmark
    python -m bench.run --out bench/results.json --only plant          # one module (bench_plant.py)
    python -m bench.run --out bench/results.json --only plant_a_full_load   # one benchmark

With ``--only``, the other entries already in the output file are kept (the file is merged);
``--fresh`` starts a new file. A benchmark that raises is recorded with its error and makes the
exit code 1; the others still run.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import os
import pkgutil
import platform
import subprocess
import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import bench

Benchmark = Callable[[], dict]


def discover() -> tuple[dict[str, tuple[str, Benchmark]], dict[str, str]]:
    """All registered benchmarks: name -> (module short name, fn); and module -> import error."""
    found: dict[str, tuple[str, Benchmark]] = {}
    broken: dict[str, str] = {}
    for info in sorted(pkgutil.iter_modules(bench.__path__), key=lambda m: m.name):
        if not info.name.startswith("bench_"):
            continue
        short = info.name.removeprefix("bench_")
        try:
            mod = importlib.import_module(f"bench.{info.name}")
        except Exception as e:  # a broken benchmark module must not hide the others
            broken[short] = f"{type(e).__name__}: {e}"
            continue
        table = getattr(mod, "BENCHMARKS", None)
        if table is None and callable(getattr(mod, "run", None)):
            table = {short: mod.run}  # a module with a single run() -> dict is one benchmark
        if not isinstance(table, dict):
            broken[short] = "no BENCHMARKS dict (or run() function)"
            continue
        for name, fn in table.items():
            if name in found:
                broken[short] = f"benchmark name {name!r} also defined in bench_{found[name][0]}"
                continue
            found[name] = (short, fn)
    return found, broken


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git_rev() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                           cwd=Path(__file__).resolve().parents[1])
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info() -> dict:
    """What the numbers were measured on."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count()
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {
        "cpu_count": os.cpu_count(),
        "cpu_usable": usable,
        "load_avg_1min": load,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "numpy": _version("numpy"),
        "onnxruntime": _version("onnxruntime"),
        "opencv": _version("opencv-python-headless") or _version("opencv-python"),
        "inspector": _version("inspector"),
        "git_rev": _git_rev(),
        "timestamp": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "item"):  # numpy scalars
        return v.item()
    return v


def run_benchmarks(names: list[str], table: dict[str, tuple[str, Benchmark]], echo=print) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for name in names:
        short, fn = table[name]
        echo(f"bench {name} ({short}) ...")
        t0 = time.perf_counter()
        try:
            res = fn()
            if not isinstance(res, dict):
                raise TypeError(f"benchmark returned {type(res).__name__}, expected a dict")
            entry = {"module": short, "wall_s": round(time.perf_counter() - t0, 3), "results": _jsonable(res)}
            echo(f"  {json.dumps(entry['results'])}")
        except Exception as e:
            entry = {"module": short, "wall_s": round(time.perf_counter() - t0, 3),
                     "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=5)}
            echo(f"  FAILED: {entry['error']}")
        out[name] = entry
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.run", description="Run the Inspector benchmarks.")
    ap.add_argument("--out", type=Path, default=Path("bench/results.json"), help="JSON file to write")
    ap.add_argument("--only", action="append", metavar="NAME",
                    help="a benchmark name or a module short name (bench_<NAME>.py); repeatable")
    ap.add_argument("--fresh", action="store_true", help="do not merge with an existing output file")
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    args = ap.parse_args(argv)

    table, broken = discover()
    if args.list:
        for name, (short, _) in table.items():
            print(f"{short:>12}  {name}")
        for short, err in broken.items():
            print(f"{short:>12}  (module broken: {err})")
        return 0
    if args.only:
        names = []
        for sel in args.only:
            picked = [n for n, (short, _) in table.items() if n == sel or short == sel]
            if not picked and sel not in broken:
                print(f"error: --only {sel!r}: no such benchmark or module (see --list)", file=sys.stderr)
                return 2
            names += [n for n in picked if n not in names]
        broken = {k: v for k, v in broken.items() if k in args.only}
    else:
        names = list(table)

    doc = {"machine": {}, "benchmarks": {}, "broken_modules": {}}
    if args.out.exists() and not args.fresh and args.only:
        try:
            old = json.loads(args.out.read_text())
            doc["benchmarks"] = dict(old.get("benchmarks", {}))
            doc["broken_modules"] = dict(old.get("broken_modules", {}))
        except (json.JSONDecodeError, OSError):
            pass
    doc["machine"] = machine_info()
    results = run_benchmarks(names, table)
    doc["benchmarks"].update(results)
    doc["broken_modules"].update(broken)
    for short in broken:
        print(f"bench module {short} could not be loaded: {broken[short]}", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(args.out)
    print(f"wrote {args.out} ({len(results)} benchmarks)")
    failed = [n for n, e in results.items() if "error" in e]
    return 1 if failed or broken else 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmarks (`make bench`, `python -m bench.run`).

Each module ``bench/bench_<area>.py`` exposes ``BENCHMARKS = {"name": fn}``; ``fn()`` takes no
arguments and returns a dict of measured numbers (a module with only a ``run()`` function
returning such a dict is registered as one benchmark named after the module) (units in the key names: ``_ms``, ``_s``,
``_fps``, ...). `bench.run` discovers them, runs them and writes one JSON file with machine info.
Benchmarks measure; they do not assert (targets may be reported as ``target_*`` and ``meets_target``).
"""

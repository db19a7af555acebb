"""The `inspector` console script: one parser, subcommands dispatched to `inspector.commands.*`.

Every subcommand lives in its own module ``inspector.commands.<name>`` with
``configure(parser)`` and ``run(args) -> int``. Only the module of the command being run is
imported (so a broken or heavy module never slows down or breaks the others); a command whose
module does not exist yet is still listed in ``--help`` and answers "not available yet"
(exit 2).

Errors the user can act on are `InspectorError`s: they are caught here, once, and printed as
``error: <message>`` on stderr without a traceback (exit 1). Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys
import traceback
from typing import Sequence

from inspector import __version__
from inspector.errors import InspectorError

#: name -> (module, one-line help). The order is the order of `inspector --help`.
COMMANDS: dict[str, tuple[str, str]] = {
    "plan": ("inspector.commands.plan", "sun/reflection-aware plan of a mission (table, GeoJSON, PNG map)"),
    "sim": ("inspector.commands.sim", "fly a whole mission on the embedded simulator"),
    "fly": ("inspector.commands.fly", "fly a mission against a MAVLink vehicle (PX4 SITL or real)"),
    "replay": ("inspector.commands.replay", "run the localization pipeline offline on a flight folder"),
    "eval": ("inspector.commands.eval", "score a run folder: paper-style tables, metrics.json, plots"),
    "dataset": ("inspector.commands.dataset", "make synthetic flight folders with ground truth"),
    "export": ("inspector.commands.export", "build the defectoscopy bundle (patches + GeoJSON) of a run"),
    "check": ("inspector.commands.check", "validate a mission: config, plant, camera, weights, time"),
    "train": ("inspector.commands.train", "train the detector networks (needs the `train` extra)"),
    "compare": ("inspector.commands.compare", "compare the patches of the same modules from two runs"),
}

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_UNAVAILABLE = 2
EXIT_INTERRUPTED = 130

log = logging.getLogger("inspector.cli")


def command_available(name: str) -> bool:
    """True when the module of command `name` exists (it is not imported)."""
    module = COMMANDS[name][0]
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def _chosen_command(argv: Sequence[str]) -> str | None:
    """The first argument that names a command (options before it are the global ones)."""
    for a in argv:
        if a == "--":
            return None
        if a.startswith("-"):
            continue
        return a if a in COMMANDS else None
    return None


def build_parser(chosen: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; only the `chosen` command's module is imported and configured.

    Parameters
    ----------
    chosen : the command about to run (None: configure nothing, e.g. for `--help`)
    """
    parser = argparse.ArgumentParser(
        prog="inspector",
        description="Autonomous PV power-plant inspection with visual localization via semantic structures.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging and tracebacks")
    parser.add_argument("--version", action="version", version=f"inspector {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        available = command_available(name)
        p = sub.add_parser(name, help=help_text if available else f"{help_text} [not available yet]",
                           description=help_text)
        p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                       help="debug logging and tracebacks")
        if not available:
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
            p.set_defaults(_run=_unavailable(name))
        elif name == chosen:
            mod = importlib.import_module(module)
            mod.configure(p)
            p.set_defaults(_run=mod.run)
    return parser


def _unavailable(name: str):
    def run(args: argparse.Namespace) -> int:
        print(f"inspector {name}: not available yet", file=sys.stderr)
        return EXIT_UNAVAILABLE

    return run


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `inspector` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = "-v" in argv or "--verbose" in argv
    try:
        chosen = _chosen_command(argv)
        if chosen is not None and not command_available(chosen):
            return _unavailable(chosen)(argparse.Namespace())
        parser = build_parser(chosen)
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:  # --help, --version, or a usage error (argparse printed it)
            return e.code if isinstance(e.code, int) else (EXIT_OK if e.code is None else EXIT_UNAVAILABLE)
        verbose = bool(getattr(args, "verbose", False))
        from inspector.ui import setup_logging

        setup_logging(verbose)
        if args.command is None:
            parser.print_help(sys.stderr)
            return EXIT_UNAVAILABLE
        return int(args._run(args) or 0)
    except InspectorError as e:
        if verbose:
            traceback.print_exc()
        print(f"error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except ModuleNotFoundError as e:  # an optional dependency (e.g. torch for `train`) is absent
        if verbose:
            traceback.print_exc()
        hint = " (a part of inspector that has not landed yet)" if (e.name or "").startswith("inspector") else \
            " (install it, e.g. pip install -e '.[train]' for training)"
        print(f"error: Python module {e.name!r} is not installed{hint}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

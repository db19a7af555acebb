"""Subcommands of the `inspector` CLI.

Each module `inspector.commands.<name>` defines ``configure(parser)`` (adds its arguments to an
`argparse.ArgumentParser`) and ``run(args) -> int`` (the exit code). Heavy dependencies are
imported inside ``run`` so `inspector --help` stays fast. `inspector.cli` lists every command of
its table even when the module is not present yet (it then answers "not available yet").
"""

"""Terminal output helpers (the rich Live dashboard of the mission lands here later).

For now: one logging setup for every command.
"""

from __future__ import annotations

import logging

_FORMAT = "%(name)s: %(message)s"


def setup_logging(verbose: bool) -> None:
    """Route the `logging` module to stderr through rich.

    Parameters
    ----------
    verbose : DEBUG level when True, INFO otherwise; third-party loggers stay at WARNING
    """
    from rich.console import Console
    from rich.logging import RichHandler

    handler = RichHandler(console=Console(stderr=True), show_path=verbose, rich_tracebacks=False,
                          log_time_format="%H:%M:%S")
    handler.setFormatter(logging.Formatter(_FORMAT))
    root = logging.getLogger()
    for old in list(root.handlers):
        if isinstance(old, RichHandler):
            root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(logging.WARNING)
    logging.getLogger("inspector").setLevel(logging.DEBUG if verbose else logging.INFO)

"""``handeye -v``: the library's own logging on stderr. Without it nothing changes (Python shows a
warning or worse on stderr, as it did); ``-v`` adds the steps the ``handeye`` and ``services``
loggers report (INFO), ``-vv`` their detail (DEBUG). Other libraries' loggers stay at warnings."""

from __future__ import annotations

import logging
import sys

LOGGERS = ("handeye", "services")
FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure(verbose: int) -> None:
    """Turn the project's loggers on at ``verbose`` (0: off, 1: INFO, 2 or more: DEBUG)."""
    if verbose <= 0:
        return
    logging.basicConfig(stream=sys.stderr, format=FORMAT)
    level = logging.INFO if verbose == 1 else logging.DEBUG
    for name in LOGGERS:
        logging.getLogger(name).setLevel(level)

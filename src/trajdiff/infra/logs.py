"""Logging set-up: the project's log records and Python warnings to stderr (light: no torch, no MLflow)."""

from __future__ import annotations

import logging
import os
import sys

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler on whatever sys.stderr is when a record is written (a redirection or a test's capture
    swaps sys.stderr after the handler was made)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler.__init__ sets it; the current sys.stderr is used instead
        pass


def setup_logging(*, level: str | None = None) -> None:
    """Send the project's log records and Python warnings to stderr, once per process (a stage's first call).

    The trajdiff loggers (and a stage script's own, __main__) log at `level` (default: TRAJDIFF_LOG_LEVEL, else
    INFO); other libraries keep WARNING. Warnings (warnings.warn) are logged too. Calling it again changes nothing
    but the level.
    Args:
        level: a logging level name (DEBUG, INFO, WARNING, ...).
    """
    level = (level or os.environ.get("TRAJDIFF_LOG_LEVEL") or "INFO").upper()
    root = logging.getLogger()
    if not any(getattr(h, "_trajdiff", False) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter(LOG_FORMAT, datefmt="%H:%M:%S"))
        handler._trajdiff = True
        root.addHandler(handler)
        if root.level == logging.NOTSET or root.level > logging.WARNING:
            root.setLevel(logging.WARNING)
        logging.captureWarnings(True)
    for name in ("trajdiff", "__main__"):
        logging.getLogger(name).setLevel(level)

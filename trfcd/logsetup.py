"""Logging set-up for the command line: journal-friendly under systemd (no timestamps), timestamps otherwise."""

from __future__ import annotations

import logging
import os
import sys


def setup_logging(verbosity: int = 0, level: str | None = None) -> None:
    """Configure the root logger once. Under systemd (JOURNAL_STREAM set) the journal adds the timestamp."""
    if level is None:
        level = "WARNING" if verbosity < 0 else ("INFO" if verbosity == 0 else "DEBUG")
    under_journal = bool(os.environ.get("JOURNAL_STREAM")) or bool(os.environ.get("INVOCATION_ID"))
    fmt = "%(levelname)s %(name)s: %(message)s" if under_journal else "%(asctime)s %(levelname)s %(name)s: %(message)s"
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(fmt))
    root.addHandler(handler)
    root.setLevel(level.upper())
